//! The integration tests of the `drr` package, in one binary: one link instead of one a file,
//! a module a topic, the shared fixtures in `common/`. `cargo test --release --test it FILTER`
//! runs a part (`FILTER` is a module path such as `io_nifti_dicom::` or a test's name).
//!
//! The tests share this process. Those that need one of their own (an environment that PoCL
//! or a cache reads once, the process's resident memory) run in a child: see `common::child`.
//! Separate binaries: tests/fuzz_inputs.rs (its allocation limit),
//! tests/mpi.rs (`--features mpi`), engine/tests/random_graphs.rs (the engine crate).

mod common;

mod analytic;
mod bad_input;
mod balancing;
mod batch;
mod bench_cmd;
mod cli;
mod cli_framing;
mod cli_outputs;
mod cluster;
mod decomposition;
mod device_mix;
mod error_reports;
mod exact;
mod extremes;
mod faults;
mod faults_opencl;
mod filters;
mod geometry;
mod graphs;
mod host_stored;
mod io_metaimage_nrrd;
mod io_nifti_dicom;
mod onepass;
mod opencl_vs_cpu;
mod output_formats;
mod physics;
mod physics_cli;
mod physics_labels;
mod pipelined;
mod plastimatch;
mod pocl_envs;
mod register;
mod shepp_logan;
mod soak;
mod storage;
mod trace;
mod viewer;
