//! `drr bench`: what a user needs to choose a device set and a mode. Four sections, each a table
//! (and JSON):
//! 1. throughput over the paper's volume sizes (a body phantom with a clinical share of air), a
//!    gantry sweep, every device set and balancing policy (`throughput.rs`);
//! 2. speed against accuracy for each ray model, step and storage, against float64 references
//!    (exact voxel paths on the phantom, analytic line integrals of ellipsoids; `accuracy.rs`);
//! 3. a registration-style loop through the library: poses change, bricks stay resident
//!    (`poses.rs`);
//! 4. `plastimatch drr` on the same volume and geometry, in the same run (`peer.rs`);
//! 5. registration sizes: small detectors on a CT-like volume, one view at a time, the fixed
//!    cost per frame, and batches of views marched in one launch per brick (`registration.rs`).
//! 6. with `--only register`: registrations from random starts (`register.rs`).
//! 7. with `--only physics`: each physics stage against the plain DRR (`physics.rs`).
//!
//! Under mpirun (`cluster.rs`) section 1 spans every rank's devices; the others are skipped.
//!
//! A benchmark, not a test: it asserts nothing about speed. Sizes that cannot run are listed
//! with the reason.

mod accuracy;
#[cfg(feature = "mpi")]
pub mod cluster;
pub mod options;
mod peer;
mod peer_ct;
mod physics;
mod pipeline;
mod poses;
mod print;
mod register;
mod registration;
pub mod report;
mod samples;
mod throughput;

use drr::DrrError;
use drr::engine::backend::sim::SimDevice;
use drr::engine::{Backend, DeviceInfo, Executor};
use drr::vocab::On;

use crate::args::{BenchArgs, BenchSection, CompositeOn};
use crate::{Failure, usage};
use options::{BenchOptions, Layout};
use report::BenchReport;

/// `drr bench`: the options from the flags, then the sections on this machine's devices (or,
/// under mpirun, across the ranks).
pub fn bench(args: &BenchArgs) -> Result<(), Failure> {
    let opts = options(args);
    #[cfg(feature = "mpi")]
    if drr::mpi::launched() {
        return crate::mpi::bench_mpi(args, &opts);
    }
    let mut print = |line: &str| println!("{line}");
    let report = match drr::open_opencl(&|_| true) {
        Ok(exec) => {
            let devices = match &args.devices {
                Some(sel) if sel.0.len() > 1 => {
                    return Err(usage(
                        "--devices: per-rank lists (separated by ';') are for mpirun (a drr built with --features mpi)",
                    )
                    .into());
                }
                Some(sel) => drr::render::select_devices(exec.devices(), sel.for_rank(0))?,
                None => exec.devices().to_vec(),
            };
            run(&exec, &devices, &opts, &mut print)?
        }
        Err(e) => {
            eprintln!("warning: {e}\nwarning: benchmarking drr's CPU reference kernels instead");
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            let devices = exec.devices().to_vec();
            run(&exec, &devices, &opts, &mut print)?
        }
    };
    if let Some(path) = &args.json {
        write_report(path, &report)?;
    }
    Ok(())
}

/// The benchmark's options as the flags set them.
fn options(args: &BenchArgs) -> BenchOptions {
    let wants = |s: BenchSection| args.only.is_empty() || args.only.contains(&s);
    let default = BenchOptions::default();
    BenchOptions {
        sizes: args.sizes.clone().map(|s| s.0).unwrap_or_else(|| {
            if args.quick {
                vec![[256, 256, 256]]
            } else {
                default.sizes.clone()
            }
        }),
        angles: args.angles,
        throughput: wants(BenchSection::Throughput),
        accuracy: wants(BenchSection::Accuracy),
        embedded: wants(BenchSection::Loop),
        peer: wants(BenchSection::Peer),
        ct: args.ct.clone(),
        registration: wants(BenchSection::Registration),
        detectors: args.detector.clone().map(|d| d.0).unwrap_or_else(|| {
            if args.quick {
                vec![[128, 128], [200, 200]]
            } else {
                default.detectors.clone()
            }
        }),
        ct_size: args.ct_size.unwrap_or(if args.quick {
            [128, 128, 34]
        } else {
            default.ct_size
        }),
        registration_views: if args.quick {
            32
        } else {
            default.registration_views
        },
        batch: args.batch as usize,
        // Only on request: it renders every size five times over.
        physics: args.only.contains(&BenchSection::Physics),
        quick: args.quick,
        step_voxels: args.step,
        poses: args.poses,
        max_config_s: args.max_config_seconds,
        trace_dir: args.trace_dir.clone(),
        register_trials: if args.only.contains(&BenchSection::Register) {
            args.trials.unwrap_or(if args.quick { 5 } else { 100 })
        } else {
            0
        },
        register_cases: if !args.register_cases.is_empty() {
            args.register_cases.clone()
        } else if args.quick {
            vec![options::RegisterCase::Phantom]
        } else {
            default.register_cases.clone()
        },
        layout: Layout {
            downsample: args.downsample,
            bricks_per_device: args.bricks_per_device as u32,
            composite: match args.composite {
                CompositeOn::Auto => On::Auto,
                CompositeOn::Host => On::Host,
            },
        },
        ..default
    }
}

/// Runs the sections `opts` asks for on `devices` of `exec`, printing as it goes.
pub fn run<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    out: &mut dyn FnMut(&str),
) -> Result<BenchReport, DrrError> {
    let mut report = BenchReport::new(
        devices
            .iter()
            .map(|d| format!("{} ({}, {})", d.label(), d.name, d.platform))
            .collect(),
        opts,
    );
    out(&format!("drr bench, {}, on {}", report.date, report.host));
    for d in &report.devices {
        out(&format!("  {d}"));
    }
    throughput::make_trace_dir(opts)?;
    if opts.throughput {
        throughput::throughput(exec, devices, opts, &mut report, out)?;
    }
    if opts.accuracy {
        accuracy::accuracy(exec, devices, opts, &mut report, out)?;
    }
    if opts.embedded {
        report.embedded = Some(poses::embedded(exec, devices, opts, out)?);
    }
    if opts.peer {
        peer::peer(exec, devices, opts, &mut report, out)?;
    }
    if opts.registration {
        report.registration = registration::registration(exec, devices, opts, out)?;
    }
    if opts.register_trials > 0 {
        let rows = register::register(exec, devices, opts, opts.register_trials, out)?;
        report.register = Some(rows);
    }
    if opts.physics {
        physics::physics(exec, devices, opts, &mut report, out)?;
    }
    Ok(report)
}

/// Writes the report as JSON.
pub fn write_report(path: &std::path::Path, report: &BenchReport) -> Result<(), DrrError> {
    let text =
        serde_json::to_string_pretty(report).map_err(|e| drr::output::OutputError::Encode {
            path: path.to_path_buf(),
            format: "report JSON",
            source: Box::new(e),
        })?;
    drr::output::write_atomic(path, text.as_bytes())?;
    println!("drr: results -> {}", path.display());
    Ok(())
}
