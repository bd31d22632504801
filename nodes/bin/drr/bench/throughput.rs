//! Section 1, throughput: the body phantom of each size swept around by the gantry, on each
//! device alone and all together, under each balancing policy; frames one at a time and two in
//! flight.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use drr::engine::{Backend, DeviceInfo, Executor, Frame, profile};
use drr::geometry::{ConeBeam, Projection};
use drr::phantom;
use drr::render::{DrrError, Renderer, Setup};
use drr::vocab::{Drr, Policy, View};
use drr::volume::Volume;

use super::options::BenchOptions;
use super::pipeline::Pipeline;
use super::print::{print_row, size_name, throughput_header};
use super::report::{BenchReport, NodeShare, Skipped, Stats, ThroughputRow, label};
use super::samples::estimate_samples;

/// `angles` views evenly over 360 degrees onto a `detector`.
pub fn sweep(detector: [usize; 2], angles: usize) -> Vec<Projection> {
    (0..angles)
        .map(|k| {
            ConeBeam {
                dim: detector,
                gantry_angle_deg: 360.0 * k as f64 / angles as f64,
                ..ConeBeam::default()
            }
            .projection()
        })
        .collect()
}

fn frame_ms(f: &Frame<Drr>) -> f64 {
    f.wall_ns as f64 / 1e6
}

fn mem_available_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?;
    line.split_whitespace()
        .nth(1)?
        .parse::<u64>()
        .ok()
        .map(|kib| kib * 1024)
}

/// Device sets to compare: each device alone, then all together.
fn device_sets(devices: &[DeviceInfo]) -> Vec<Vec<DeviceInfo>> {
    let mut sets: Vec<Vec<DeviceInfo>> = devices.iter().map(|d| vec![d.clone()]).collect();
    if devices.len() > 1 {
        sets.push(devices.to_vec());
    }
    sets
}

/// Runs the section, a row (or a skipped entry) per size, device set and policy.
pub fn throughput<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    report: &mut BenchReport,
    out: &mut dyn FnMut(&str),
) -> Result<(), DrrError> {
    throughput_header(opts, out);
    let views = sweep(opts.detector, opts.angles.max(1));
    for (si, &size) in opts.sizes.iter().enumerate() {
        let last = si + 1 == opts.sizes.len();
        let name = size_name(size);
        if let Some(reason) = host_memory_short(size) {
            out(&format!("{name:<16} skipped: {reason}"));
            report.skipped.push(Skipped {
                size,
                devices: "all".into(),
                reason,
            });
            continue;
        }
        let (volume, samples) = build_phantom(size, &views[0], opts, out);
        for set in device_sets(devices) {
            for policy in policies(set.len()) {
                let trace = opts.trace_dir.as_ref().filter(|_| last).map(|d| {
                    d.join(format!(
                        "trace-{name}-{}-{policy:?}.json",
                        label(&set).replace('+', "_")
                    ))
                });
                match throughput_one(exec, &set, *policy, &volume, &views, opts, trace.as_deref()) {
                    Ok(mut row) => {
                        row.samples_per_frame = samples;
                        row.gsamples_per_s = samples * row.fps.median / 1e9;
                        print_row(&row, out);
                        report.throughput.push(row);
                    }
                    Err(e) => {
                        let reason = e.to_string();
                        out(&format!(
                            "{name:<16} {:<18} {:<15} skipped: {reason}",
                            label(&set),
                            format!("{policy:?}")
                        ));
                        report.skipped.push(Skipped {
                            size,
                            devices: format!("{} {policy:?}", label(&set)),
                            reason,
                        });
                    }
                }
            }
        }
    }
    Ok(())
}

/// Why this host cannot hold the float volume of `size` (the renderer reads it while
/// uploading), if it cannot.
pub fn host_memory_short(size: [usize; 3]) -> Option<String> {
    let voxels: u64 = size.iter().map(|&d| d as u64).product();
    let need = voxels * 4 + (256 << 20);
    let avail = mem_available_bytes()?;
    (need > avail).then(|| {
        format!(
            "the volume needs {} MiB of host memory, {} MiB available",
            need >> 20,
            avail >> 20
        )
    })
}

/// The body phantom of `size` and the samples a frame marches at `view`.
pub fn build_phantom(
    size: [usize; 3],
    view: &Projection,
    opts: &BenchOptions,
    out: &mut dyn FnMut(&str),
) -> (Arc<Volume>, f64) {
    let t = Instant::now();
    let volume = Arc::new(phantom::body(size));
    let samples = estimate_samples(
        &volume,
        view,
        opts.step_voxels * opts.layout.downsample as f32,
    );
    out(&format!(
        "{:<16} (phantom built in {:.1} s; about {:.0} M samples per frame at the first angle)",
        size_name(size),
        t.elapsed().as_secs_f64(),
        samples / 1e6
    ));
    (volume, samples)
}

/// The policies compared on a set of `devices` devices.
pub fn policies(devices: usize) -> &'static [Policy] {
    if devices > 1 {
        &[
            Policy::LoadBalanced,
            Policy::MemoryBalanced,
            Policy::Dynamic,
        ]
    } else {
        &[Policy::Equal]
    }
}

/// Creates `--trace-dir` before anything runs, so that a bad path fails at once rather than
/// after the sweep it was to record.
pub fn make_trace_dir(opts: &BenchOptions) -> Result<(), DrrError> {
    match &opts.trace_dir {
        // A path the user gave that cannot be a folder: bad input.
        Some(d) => std::fs::create_dir_all(d)
            .map_err(|e| DrrError::usage(format!("--trace-dir {}: {e}", d.display()))),
        None => Ok(()),
    }
}

/// The views a set renders within the time budget, a warm frame having taken `first_s`:
/// every `stride`-th of the sweep.
pub fn budget_stride(first_s: f64, views: usize, opts: &BenchOptions) -> usize {
    let budget_views = ((opts.max_config_s / first_s.max(1e-6)) as usize).clamp(1, views);
    views.div_ceil(budget_views)
}

pub fn budget_note(chosen: usize, views: usize, opts: &BenchOptions) -> String {
    if chosen < views {
        format!("{chosen} of {views} views within {} s", opts.max_config_s)
    } else {
        String::new()
    }
}

fn throughput_one<B: Backend>(
    exec: &Executor<B>,
    set: &[DeviceInfo],
    policy: Policy,
    volume: &Arc<Volume>,
    views: &[Projection],
    opts: &BenchOptions,
    trace: Option<&Path>,
) -> Result<ThroughputRow, DrrError> {
    let graph = Arc::new(Pipeline::throughput(policy, opts).graph()?);
    let t = Instant::now();
    let setup = Setup {
        max_detector: opts.detector,
        devices: Some(set),
        ..Setup::default()
    };
    let mut r = Renderer::with(exec, graph, volume.clone(), setup)?;
    let upload_s = t.elapsed().as_secs_f64();
    // Warm-up: kernels build on first use, so the budget goes by a second frame.
    let (_, first) = r.render_frame(&views[0])?;
    let warm = if frame_ms(&first) / 1e3 < opts.max_config_s / 4.0 {
        r.render_frame(&views[0])?.1
    } else {
        first
    };
    // Slow sets render an even subset of the sweep within the time budget.
    let stride = budget_stride(frame_ms(&warm) / 1e3, views.len(), opts);
    let chosen: Vec<&Projection> = views.iter().step_by(stride).collect();
    let mut frames = Vec::with_capacity(chosen.len());
    let mut times = Vec::with_capacity(chosen.len());
    for p in &chosen {
        let t = Instant::now();
        // Only the records are kept (the renderer hands the output bytes back to its session):
        // holding every frame's image would make each next frame allocate (and page-fault)
        // fresh memory, which an app's loop does not.
        let (_, f) = r.render_frame(p)?;
        times.push(t.elapsed().as_secs_f64());
        frames.push(f);
    }
    // The same views with two frames in flight: the sweep's throughput.
    let posed: Vec<View> = chosen.iter().map(|p| View::new(**p)).collect();
    // Warm-up, as for one view at a time: the first frame beside another allocates the second
    // copies of what frames write, which the sweep's steady state does not pay.
    if frame_ms(&warm) / 1e3 < opts.max_config_s / 8.0 {
        r.render_views(&posed[..posed.len().min(3)], |_, _, _| Ok(()))?;
    }
    let mut overlapped = Vec::with_capacity(posed.len());
    let t = Instant::now();
    let mut last = t;
    let mut view_fps = Vec::with_capacity(posed.len());
    r.render_views(&posed, |_, _, f| {
        let now = Instant::now();
        view_fps.push(1.0 / (now - last).as_secs_f64().max(1e-9));
        last = now;
        overlapped.push(f);
        Ok(())
    })?;
    let overlapped_fps = posed.len() as f64 / t.elapsed().as_secs_f64();
    let overlapped_view_fps = Stats::of(&view_fps);
    if let Some(path) = trace {
        let write = |path: &Path, frames: &[Frame<Drr>]| -> Result<(), DrrError> {
            let mut t = drr::engine::Trace::for_session(r.session());
            for f in frames {
                t.push_frame(f);
            }
            let bytes = t
                .to_chrome_bytes()
                .map_err(|e| drr::output::OutputError::Encode {
                    path: path.to_path_buf(),
                    format: "Chrome trace JSON",
                    source: Box::new(e),
                })?;
            Ok(drr::output::write_atomic(path, &bytes)?)
        };
        write(path, &frames)?;
        write(&path.with_extension("overlapped.json"), &overlapped)?;
    }
    let fps: Vec<f64> = times.iter().map(|s| 1.0 / s).collect();
    let records: Vec<_> = frames.iter().map(|f| f.into()).collect();
    let prof = profile(r.plan(), &records);
    let nodes = prof
        .rows
        .iter()
        .map(|row| NodeShare {
            device: row.device.clone(),
            node: row.node.clone(),
            share: row.share,
        })
        .collect();
    let busy: f64 = prof
        .devices
        .iter()
        .filter(|d| d.placement.device().is_some())
        .map(|d| d.busy_ns as f64)
        .sum();
    let device_share = prof
        .devices
        .iter()
        .filter(|d| d.placement.device().is_some())
        .map(|d| {
            (
                d.device.clone(),
                if busy > 0.0 {
                    d.busy_ns as f64 / busy
                } else {
                    0.0
                },
            )
        })
        .collect();
    let memory_bytes = r
        .plan()
        .resident_by_device()
        .into_iter()
        .map(|(id, b)| (r.plan().device(id).map_or("?".into(), |d| d.label()), b))
        .collect();
    let note = budget_note(chosen.len(), views.len(), opts);
    Ok(ThroughputRow {
        size: volume.dims,
        devices: label(set),
        policy: format!("{policy:?}"),
        views: chosen.len(),
        fps: Stats::of(&fps),
        frame_ms: Stats::of(&times.iter().map(|s| s * 1e3).collect::<Vec<_>>()),
        overlapped_fps: Some(overlapped_fps),
        overlapped_view_fps: Some(overlapped_view_fps),
        upload_s,
        memory_bytes,
        nodes,
        device_share,
        bricks: r.plan().parts.len(),
        samples_per_frame: 0.0,
        gsamples_per_s: 0.0,
        note,
        mpi: None,
    })
}
