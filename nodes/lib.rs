//! drr: digitally reconstructed radiographs on every OpenCL device at once.
//!
//! This crate is the DRR vocabulary on top of `drr-engine` (which knows nothing of X-rays):
//! volumes, geometry, bricks, the pipeline nodes with a CPU reference for every kernel, and the
//! facade apps embed.
//!
//! ```no_run
//! use std::sync::Arc;
//! let exec = drr::open_opencl(&|_| true)?;                      // every OpenCL device
//! let volume = Arc::new(drr::phantom::thorax([128, 128, 96]));   // CT in HU
//! let graph = Arc::new(drr::parse_graph("default", drr::DEFAULT_GRAPH)?);
//! let view = drr::ConeBeam::default();
//! let mut renderer = drr::Renderer::new(&exec, graph, volume, view.dim)?;
//! let image = renderer.render(&view.projection())?;             // Vec<f32>, rows x cols
//! println!("{} x {}, max {}", image.rows, image.cols, image.max());
//! # Ok::<(), drr::DrrError>(())
//! ```

pub mod brick;
pub mod calibration;
pub mod cluster;
pub mod framing;
pub mod geometry;
pub mod graph_builder;
pub mod io;
pub mod kernels;
#[cfg(feature = "mpi")]
pub mod mpi;
pub mod output;
pub mod phantom;
pub mod physics;
pub mod reference;
pub mod register;
pub mod render;
pub mod scene;
mod trace_hook;
pub mod vocab;
pub mod volume;

pub use drr_engine as engine;
pub use geometry::{ConeBeam, Projection, Source};
pub use render::{
    DrrError, DrrGraph, Image, Renderer, Setup, Warning, load_graph, open_opencl, open_simulated,
    parse_graph,
};
pub use vocab::{DrrNode, ImageKind};
pub use volume::{Units, Volume};

/// Compiles the README's Rust examples as doc tests.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;

/// The paper's sort-last pipeline (graphs/default.ron).
pub const DEFAULT_GRAPH: &str = include_str!("../graphs/default.ron");
