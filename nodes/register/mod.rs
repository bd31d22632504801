//! 2D/3D registration: find the pose of the CT that makes its DRRs match one or more X-rays.
//!
//! ```text
//! targets (image + projection + mask) --Registration::new--> checked for the metric
//!   --run(renderers)--> for each stage (coarse to fine):
//!        optimizer proposes a batch of poses (CMA-ES: its population; Nelder-Mead: a simplex)
//!        host:   --PoseRenderer::render_batch--> one DRR per pose and target view
//!                --Prepared::score--> similarity per view (f64, the reference)
//!        device: --PoseScorer::score_batch--> the registration graph renders the batch (every
//!                candidate x every view) as one frame, the batched march in one launch per
//!                brick, and its `Similarity` node scores each view against its target there;
//!                only their sums reach the host
//!        mean over views --> loss = -similarity
//!   --> RegistrationResult (pose, metric, history, evaluations, seconds per stage, converged)
//! ```
//!
//! | file | job |
//! |---|---|
//! | `metric.rs` | NCC, gradient NCC, multiscale NCC, mutual information: CPU references (f64) with masks |
//! | `target.rs` | a target image with its view and mask; the detector pyramid |
//! | `image2d.rs` | reading targets: PNG, TIFF, PFM, NPY, DICOM DX/CR/RT Image; intensity conventions |
//! | `optim.rs` | the batch objective, stop reasons and outcome the optimizers share |
//! | `cmaes.rs` | CMA-ES, one batch per generation (the global stage) |
//! | `simplex.rs` | Nelder-Mead (the local stage) |
//! | `scale.rs` | pose parameters in comparable units (1 unit = 1 degree = the arc at the body's radius) |
//! | `registration.rs` | stages, the loop, results; `PoseRenderer` over `Renderer` or a closure |
//! | `mtre.rs` | target registration error, 3D and projected |
//! | `device.rs` | the device evaluator: `DeviceScorer` over a registration graph (render graph + `Similarity`); an optimizer step's candidates x views are one batch frame |
//! | `pyramid.rs` | the volume pyramid: a level's graph with `Downsample` (coarse stages march a smaller volume) |
//!
//! Poses are `drr::geometry::Pose`: rotations about the volume centre, x first, degrees, then a
//! translation in mm, as `drr render --pose` takes them. Several targets (e.g. AP and lateral,
//! each with its own projection) are registered jointly: the loss is the mean of their
//! similarities, so a second view pins the depth a single view cannot see.
//!
//! ```no_run
//! use std::sync::Arc;
//! use drr::register::{Metric, Registration, Target};
//! let exec = drr::open_opencl(&|_| true)?;
//! let volume = Arc::new(drr::phantom::thorax([128, 128, 96]));
//! let graph = Arc::new(drr::parse_graph("default", drr::DEFAULT_GRAPH)?);
//! let view = drr::ConeBeam { dim: [128, 128], ..drr::ConeBeam::default() }.projection();
//! let mut renderer = drr::Renderer::new(&exec, graph, volume, [128, 128])?;
//! let xray = drr::register::image2d::read(
//!     std::path::Path::new("ap.png"),
//!     drr::register::image2d::Intensity::Auto,
//! )?;
//! let registration = Registration::new(vec![Target::new(xray.image, view)], Metric::GradNcc)?;
//! let result = registration.run(&mut [&mut renderer])?;
//! println!("{:?} (converged: {}, {})", result.pose_array(), result.converged, result.stop);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod cmaes;
pub mod device;
mod error;
pub mod image2d;
pub mod metric;
pub mod mtre;
pub mod optim;
pub mod pyramid;
mod registration;
mod scale;
pub mod simplex;
mod target;

pub use cmaes::CmaesOptions;
pub use device::{DeviceScorer, registration_graph};
pub use error::RegisterError;
pub use metric::{Metric, MetricError, Prepared};
pub use optim::{Outcome, Stop};
pub use pyramid::{PyramidError, assign_levels, downsampled};
pub use registration::{
    Optimizer, PoseRenderer, PoseScorer, PoseView, Progress, Registration, RegistrationResult,
    Stage, StageReport,
};
pub use scale::ParamScale;
pub use simplex::NelderMeadOptions;
pub use target::{MaskError, Target, coarsened_projection, mask_weights};

#[cfg(test)]
mod tests;
