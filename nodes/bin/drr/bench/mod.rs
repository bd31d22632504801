//! `drr bench`: the command (the benchmark itself is in `sections.rs`).

pub mod sections;

use drr::DrrError;
use drr::engine::backend::sim::SimDevice;

use crate::args::{BenchArgs, BenchSection, CompositeOn};
use crate::usage;

pub fn bench(args: &BenchArgs) -> Result<(), DrrError> {
    let wants = |s: BenchSection| args.only.is_empty() || args.only.contains(&s);
    let default = sections::BenchOptions::default();
    let opts = sections::BenchOptions {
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
        quick: args.quick,
        step_voxels: args.step,
        poses: args.poses,
        max_config_s: args.max_config_seconds,
        trace_dir: args.trace_dir.clone(),
        layout: sections::Layout {
            downsample: args.downsample,
            bricks_per_device: args.bricks_per_device as usize,
            composite: match args.composite {
                CompositeOn::Auto => "Auto",
                CompositeOn::Host => "Host",
            },
        },
        ..default
    };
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
                    ));
                }
                Some(sel) => drr::render::select_devices(exec.devices(), sel.for_rank(0))?,
                None => exec.devices().to_vec(),
            };
            sections::run(&exec, &devices, &opts, &mut print)?
        }
        Err(e) => {
            eprintln!("warning: {e}\nwarning: benchmarking drr's CPU reference kernels instead");
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            let devices = exec.devices().to_vec();
            sections::run(&exec, &devices, &opts, &mut print)?
        }
    };
    if let Some(path) = &args.json {
        write_report(path, &report)?;
    }
    Ok(())
}

pub fn write_report(
    path: &std::path::Path,
    report: &sections::BenchReport,
) -> Result<(), DrrError> {
    let text =
        serde_json::to_string_pretty(report).map_err(|e| DrrError::Invalid(e.to_string()))?;
    drr::output::write_atomic(path, text.as_bytes()).map_err(|e| DrrError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    println!("drr: results -> {}", path.display());
    Ok(())
}
