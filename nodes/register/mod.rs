//! 2D/3D registration: find the pose of the CT that makes its DRRs match X-rays.

pub mod cmaes;
pub mod metric;
pub mod optim;
pub mod simplex;
