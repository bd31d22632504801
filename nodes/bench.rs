//! `drr bench`: what a user needs to choose a device set and a mode. Four sections, each a table
//! (and JSON):
//! 1. throughput over the paper's volume sizes (a body phantom with a clinical share of air), a
//!    gantry sweep, every device set and balancing policy;
//! 2. speed against accuracy for each ray model, step and storage, against float64 references
//!    (exact voxel paths on the phantom, analytic line integrals of ellipsoids);
//! 3. a registration-style loop through the library: poses change, bricks stay resident;
//! 4. `plastimatch drr` on the same volume and geometry, in the same run.
//!
//! Under mpirun ([`run_cluster`]) section 1 spans every rank's devices; the others are skipped.
//!
//! A benchmark, not a test: it asserts nothing about speed. Sizes that cannot run are listed
//! with the reason.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Instant;

use drr_engine::{Backend, DeviceInfo, DeviceKind, Executor, Frame, profile};
use serde::{Deserialize, Serialize};

use crate::cluster::{
    ClusterError, ClusterRenderer, ClusterSetup, ClusterVolume, Comm, Compositing, Transport,
};
use crate::geometry::{ConeBeam, Pose, Projection};
use crate::render::{DrrError, Renderer, Setup};
use crate::vocab::View;
use crate::volume::Volume;
use crate::{phantom, reference};

/// The paper's volume sizes (x, y, z voxels).
pub const PAPER_SIZES: [[usize; 3]; 6] = [
    [512, 512, 512],
    [1024, 512, 512],
    [1024, 1024, 512],
    [1024, 1024, 1024],
    [2048, 1024, 1024],
    [2048, 2048, 1024],
];

/// Attenuation of water used throughout (1/mm at 70 keV, as the default graph).
const MU_WATER: f64 = 0.0194;

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub sizes: Vec<[usize; 3]>,
    /// Views in the gantry sweep (evenly over 360 degrees).
    pub angles: usize,
    pub detector: [usize; 2],
    pub throughput: bool,
    pub accuracy: bool,
    pub embedded: bool,
    pub peer: bool,
    /// Smaller scenes everywhere (a first look in seconds rather than minutes).
    pub quick: bool,
    /// The throughput pipeline's march.
    pub model: &'static str,
    pub step_voxels: f32,
    pub storage: &'static str,
    /// Poses in the embedded loop.
    pub poses: usize,
    /// A device set that would take longer than this for the sweep renders fewer views.
    pub max_config_s: f64,
    /// Writes a Chrome trace of each device set's sweep of the last size here.
    pub trace_dir: Option<std::path::PathBuf>,
    /// The throughput pipeline's downsampling (a speed mode matched to a detector coarser than
    /// the voxels), bricks per device and composite placement.
    pub layout: Layout,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            sizes: PAPER_SIZES.to_vec(),
            angles: 36,
            detector: [512, 512],
            throughput: true,
            accuracy: true,
            embedded: true,
            peer: true,
            quick: false,
            model: "Trilinear",
            step_voxels: 1.0,
            storage: "I16",
            poses: 1000,
            max_config_s: 60.0,
            trace_dir: None,
            layout: Layout::default(),
        }
    }
}

/// Parses `512^3`, `1024x512x512` or `paper`.
pub fn parse_sizes(s: &str) -> Result<Vec<[usize; 3]>, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if part == "paper" {
            out.extend(PAPER_SIZES);
            continue;
        }
        let dims: Vec<usize> = if let Some(n) = part.strip_suffix("^3") {
            let n = n
                .parse::<usize>()
                .map_err(|_| format!("\"{part}\": expected N^3 or XxYxZ"))?;
            vec![n; 3]
        } else {
            part.split('x')
                .map(|v| {
                    v.parse::<usize>()
                        .map_err(|_| format!("\"{part}\": expected N^3 or XxYxZ"))
                })
                .collect::<Result<_, _>>()?
        };
        if dims.len() != 3 || dims.iter().any(|&d| d == 0 || d > 65536) {
            return Err(format!("\"{part}\": three sizes from 1 to 65536 voxels"));
        }
        out.push([dims[0], dims[1], dims[2]]);
    }
    if out.is_empty() {
        Err(format!("\"{s}\" names no size"))
    } else {
        Ok(out)
    }
}

/// Median, min and max of a sample.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Stats {
    pub median: f64,
    pub min: f64,
    pub max: f64,
}

impl Stats {
    pub fn of(v: &[f64]) -> Stats {
        if v.is_empty() {
            return Stats::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            (s[n / 2 - 1] + s[n / 2]) / 2.0
        };
        Stats {
            median,
            min: s[0],
            max: s[n - 1],
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeShare {
    pub device: String,
    pub node: String,
    pub share: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ThroughputRow {
    pub size: [usize; 3],
    pub devices: String,
    pub policy: String,
    pub views: usize,
    pub fps: Stats,
    pub frame_ms: Stats,
    /// The same views through `Renderer::render_views` (two frames in flight): views over
    /// the sweep's wall time. None where it was not measured (MPI rows).
    pub overlapped_fps: Option<f64>,
    /// The same sweep view by view: 1 / the time from one view's image to the next (the first
    /// from the sweep's start), median, min and max.
    pub overlapped_view_fps: Option<Stats>,
    pub upload_s: f64,
    /// Resident bytes per device after setup.
    pub memory_bytes: Vec<(String, u64)>,
    /// Share of each device's busy time per node (the paper's Fig. 5).
    pub nodes: Vec<NodeShare>,
    /// Share of render time per device.
    pub device_share: Vec<(String, f64)>,
    pub bricks: usize,
    /// Samples (or cells) the march evaluates per frame, estimated on a subsampled detector at
    /// the sweep's first angle, and the resulting rate at the median fps.
    pub samples_per_frame: f64,
    pub gsamples_per_s: f64,
    pub note: String,
    /// Across MPI ranks (`mpirun -np N drr bench`): where the devices are and what compositing
    /// costs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mpi: Option<ClusterCost>,
}

/// A throughput row's cluster side, measured at rank 0.
#[derive(Clone, Debug, Serialize)]
pub struct ClusterCost {
    pub ranks: usize,
    /// Each device of the set (labels of the whole cluster) and its rank.
    pub device_ranks: Vec<(String, usize)>,
    pub scheme: String,
    /// Per frame, from the last partial image being ready to the sum on rank 0 (ms).
    pub composite_ms: Stats,
    /// Rank 0's exchange (waiting included), adding and collecting the bands: medians, ms.
    pub exchange_ms: f64,
    pub sum_ms: f64,
    pub collect_ms: f64,
    /// Pixel data rank 0 received per frame (median, KiB).
    pub kib_in: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Skipped {
    pub size: [usize; 3],
    pub devices: String,
    pub reason: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct AccuracyRow {
    pub scene: String,
    pub model: String,
    pub step_voxels: Option<f32>,
    pub storage: String,
    pub devices: String,
    pub fps: f64,
    pub max_abs: f64,
    pub rms_rel: f64,
    pub psnr_db: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct LoopReport {
    pub poses: usize,
    pub devices: String,
    pub fps: f64,
    pub frame_ms: Stats,
    /// Wall time per frame beyond the busiest device's command time.
    pub overhead_ms: Stats,
    /// Normalised cross-correlation with the target at the first and best poses.
    pub ncc_first: f64,
    pub ncc_best: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct PeerRow {
    pub ours: String,
    pub theirs: String,
    pub devices: String,
    pub our_frame_ms: f64,
    pub their_frame_ms: f64,
    /// Their time per frame over ours: above 1, drr is faster.
    pub speedup: f64,
    /// Largest |difference| over the image maximum.
    pub max_rel_diff: f64,
    pub rms_rel_diff: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct BenchReport {
    pub date: String,
    pub host: String,
    pub devices: Vec<String>,
    pub options: String,
    pub throughput: Vec<ThroughputRow>,
    pub skipped: Vec<Skipped>,
    pub accuracy: Vec<AccuracyRow>,
    pub embedded: Option<LoopReport>,
    pub peer: Vec<PeerRow>,
    pub peer_skipped: Option<String>,
    /// Sections asked for but not run, and why (under mpirun).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub not_run: Vec<String>,
}

fn label(devices: &[DeviceInfo]) -> String {
    devices
        .iter()
        .map(|d| d.label())
        .collect::<Vec<_>>()
        .join("+")
}

fn sweep(detector: [usize; 2], angles: usize) -> Vec<Projection> {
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

/// The benchmark pipeline: HU -> mu once per brick, one march, tiles added where they are.
pub fn graph_text(policy: &str, model: &str, step_voxels: f32, storage: &str, hu: bool) -> String {
    graph_text_with(policy, model, step_voxels, storage, hu, Layout::default())
}

/// How the throughput pipeline spreads its work, past the march itself.
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    /// Average this many voxels per axis into one first (1: none).
    pub downsample: u32,
    /// Bricks on each device.
    pub bricks_per_device: usize,
    /// Where the tiles are added (`Composite(on: ..)`, RON).
    pub composite: &'static str,
}

impl Default for Layout {
    fn default() -> Self {
        Layout {
            downsample: 1,
            bricks_per_device: 1,
            composite: "Auto",
        }
    }
}

/// As [`graph_text`], laid out as `layout` says.
pub fn graph_text_with(
    policy: &str,
    model: &str,
    step_voxels: f32,
    storage: &str,
    hu: bool,
    layout: Layout,
) -> String {
    let Layout {
        downsample,
        bricks_per_device,
        composite,
    } = layout;
    let down = if downsample > 1 {
        format!("Downsample(factor: {downsample})")
    } else {
        String::new()
    };
    let hu_op = if hu {
        format!("HuToMu(mu_water_per_mm: {MU_WATER})")
    } else {
        String::new()
    };
    let ops: Vec<String> = [hu_op, down]
        .into_iter()
        .filter(|o| !o.is_empty())
        .collect();
    let hu = !ops.is_empty();
    let mu = if hu {
        format!("\"mu\": PreFilter(ops: [{}]),", ops.join(", "))
    } else {
        String::new()
    };
    let edges = if hu {
        r#"("split", "mu"), ("mu", "march"),"#
    } else {
        r#"("split", "march"),"#
    };
    format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(policy: {policy}, bricks_per_device: {bricks_per_device}),
            {mu}
            "march": RayMarch(model: {model}, step_voxels: {step_voxels:?}, storage: {storage}),
            "sum": Composite(on: {composite}),
        }}, edges: [{edges} ("march", "sum")])"#
    )
}

/// The throughput section's pipeline under `policy`, as the options set it.
fn throughput_graph(policy: &str, opts: &BenchOptions) -> String {
    graph_text_with(
        policy,
        opts.model,
        opts.step_voxels,
        opts.storage,
        true,
        opts.layout,
    )
}

fn frame_ms(f: &Frame) -> f64 {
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

/// Runs the sections `opts` asks for on `devices` of `exec`, printing as it goes.
pub fn run<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    out: &mut dyn FnMut(&str),
) -> Result<BenchReport, DrrError> {
    let mut report = BenchReport {
        date: today(),
        host: host_name(),
        devices: devices
            .iter()
            .map(|d| format!("{} ({}, {})", d.label(), d.name, d.platform))
            .collect(),
        options: format!("{opts:?}"),
        ..BenchReport::default()
    };
    out(&format!("drr bench, {}, on {}", report.date, report.host));
    for d in &report.devices {
        out(&format!("  {d}"));
    }
    make_trace_dir(opts)?;
    if opts.throughput {
        throughput(exec, devices, opts, &mut report, out)?;
    }
    if opts.accuracy {
        accuracy(exec, devices, opts, &mut report, out)?;
    }
    if opts.embedded {
        report.embedded = Some(embedded(exec, devices, opts, out)?);
    }
    if opts.peer {
        peer(exec, devices, opts, &mut report, out)?;
    }
    Ok(report)
}

fn throughput<B: Backend>(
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
                        "trace-{name}-{}-{policy}.json",
                        label(&set).replace('+', "_")
                    ))
                });
                match throughput_one(exec, &set, policy, &volume, &views, opts, trace.as_deref()) {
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
                            policy
                        ));
                        report.skipped.push(Skipped {
                            size,
                            devices: format!("{} {policy}", label(&set)),
                            reason,
                        });
                    }
                }
            }
        }
    }
    Ok(())
}

fn throughput_header(opts: &BenchOptions, out: &mut dyn FnMut(&str)) {
    out(&format!(
        "\n1. Throughput: body phantom (HU), {} march step {} voxel(s), {} bricks{}{}, composite {}, {}x{} detector, {} views over 360 deg",
        opts.model,
        opts.step_voxels,
        opts.storage,
        if opts.layout.bricks_per_device > 1 {
            format!(", {} per device", opts.layout.bricks_per_device)
        } else {
            String::new()
        },
        if opts.layout.downsample > 1 {
            format!(", downsampled {}x", opts.layout.downsample)
        } else {
            String::new()
        },
        opts.layout.composite,
        opts.detector[0],
        opts.detector[1],
        opts.angles
    ));
    out(&format!(
        "{:<16} {:<18} {:<15} {:>5} {:>9} {:>9} {:>9} {:>11} {:>9} {:>8}  {}",
        "volume",
        "devices",
        "policy",
        "views",
        "fps med",
        "min",
        "max",
        "2 in flight",
        "(med)",
        "upload s",
        "memory per device; time per node"
    ));
}

fn size_name(size: [usize; 3]) -> String {
    format!("{}x{}x{}", size[0], size[1], size[2])
}

/// Why this host cannot hold the float volume of `size` (the renderer reads it while
/// uploading), if it cannot.
fn host_memory_short(size: [usize; 3]) -> Option<String> {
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
fn build_phantom(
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

fn print_row(row: &ThroughputRow, out: &mut dyn FnMut(&str)) {
    let shares = row
        .device_share
        .iter()
        .map(|(d, f)| format!("{d} {:.0}%", 100.0 * f))
        .collect::<Vec<_>>()
        .join(" ");
    let mem = row
        .memory_bytes
        .iter()
        .map(|(d, b)| format!("{d} {} MiB", b >> 20))
        .collect::<Vec<_>>()
        .join(", ");
    let nodes = row
        .nodes
        .iter()
        .filter(|n| n.share >= 0.01)
        .map(|n| format!("{} {} {:.0}%", n.device, n.node, 100.0 * n.share))
        .collect::<Vec<_>>()
        .join(", ");
    let mpi = row.mpi.as_ref().map_or(String::new(), |m| {
        format!(
            "; compositing ({}) {:.3} ms/frame median ({:.3}..{:.3}; rank 0: exchange {:.3}, add {:.3}, collect {:.3} ms, {:.1} KiB in)",
            m.scheme,
            m.composite_ms.median,
            m.composite_ms.min,
            m.composite_ms.max,
            m.exchange_ms,
            m.sum_ms,
            m.collect_ms,
            m.kib_in
        )
    });
    out(&format!(
        "{:<16} {:<18} {:<15} {:>5} {:>9.1} {:>9.1} {:>9.1} {:>11} {:>9} {:>8.2}  {mem}; render time {shares}; {nodes}; {:.2} G samples/s{mpi}{}",
        size_name(row.size),
        row.devices,
        row.policy,
        row.views,
        row.fps.median,
        row.fps.min,
        row.fps.max,
        row.overlapped_fps
            .map_or("-".to_string(), |f| format!("{f:.1}")),
        row.overlapped_view_fps
            .map_or("-".to_string(), |f| format!("{:.1}", f.median)),
        row.upload_s,
        row.gsamples_per_s,
        if row.note.is_empty() {
            String::new()
        } else {
            format!(" ({})", row.note)
        }
    ));
}

/// The policies compared on a set of `devices` devices.
fn policies(devices: usize) -> &'static [&'static str] {
    if devices > 1 {
        &["LoadBalanced", "MemoryBalanced", "Dynamic"]
    } else {
        &["Equal"]
    }
}

/// Creates `--trace-dir` before anything runs, so that a bad path fails at once rather than
/// after the sweep it was to record.
fn make_trace_dir(opts: &BenchOptions) -> Result<(), DrrError> {
    match &opts.trace_dir {
        Some(d) => std::fs::create_dir_all(d).map_err(|e| DrrError::Io {
            path: d.display().to_string(),
            message: format!("--trace-dir: {e}"),
        }),
        None => Ok(()),
    }
}

/// The views a set renders within the time budget, a warm frame having taken `first_s`:
/// every `stride`-th of the sweep.
fn budget_stride(first_s: f64, views: usize, opts: &BenchOptions) -> usize {
    let budget_views = ((opts.max_config_s / first_s.max(1e-6)) as usize).clamp(1, views);
    views.div_ceil(budget_views)
}

fn budget_note(chosen: usize, views: usize, opts: &BenchOptions) -> String {
    if chosen < views {
        format!("{chosen} of {views} views within {} s", opts.max_config_s)
    } else {
        String::new()
    }
}

fn throughput_one<B: Backend>(
    exec: &Executor<B>,
    set: &[DeviceInfo],
    policy: &str,
    volume: &Arc<Volume>,
    views: &[Projection],
    opts: &BenchOptions,
    trace: Option<&Path>,
) -> Result<ThroughputRow, DrrError> {
    let text = throughput_graph(policy, opts);
    let graph = Arc::new(crate::parse_graph("bench", &text)?);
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
        let write = |path: &Path, frames: &[Frame]| {
            let mut t = drr_engine::Trace::for_session(r.session());
            for f in frames {
                t.push_frame(f);
            }
            let bytes = t.to_chrome_bytes().map_err(|e| DrrError::Io {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
            crate::output::write_atomic(path, &bytes)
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
        policy: policy.to_string(),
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

/// `mpirun -np N drr bench`: every rank calls this with its own devices and the same options.
/// Throughput renders on every rank's devices at once, the layout spanning them, for each
/// policy; every rank builds the same phantom. The other sections measure one process and are
/// skipped. Rank 0 prints and gets the report.
pub fn run_cluster<B: Backend, T: Transport>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    compositing: Compositing,
    mut comm: Comm<T>,
    out: &mut dyn FnMut(&str),
) -> Result<Option<BenchReport>, ClusterError> {
    let (me, n) = (comm.rank(), comm.size());
    let mut say = |line: &str| {
        if me == 0 {
            out(line)
        }
    };
    let slow = comm.timeout.max(crate::cluster::SETUP_TIMEOUT);
    let host = comm.host().to_string();
    let mine: Vec<(String, String)> = devices
        .iter()
        .map(|d| {
            (
                d.kind.to_string(),
                format!("({}, {}) on rank {me} ({host})", d.name, d.platform),
            )
        })
        .collect();
    let mut described = Vec::new();
    for list in gather::<Vec<(String, String)>, _, _>(&mut comm, &mine, slow, "exchanging devices")?
    {
        for (kind, d) in list {
            described.push(format!("{kind}{} {d}", described.len()));
        }
    }
    let total = described.len();
    let mut report = BenchReport {
        date: today(),
        host: format!("{} (rank 0 of {n} MPI ranks)", host_name()),
        devices: described,
        options: format!("{opts:?}"),
        ..BenchReport::default()
    };
    say(&format!(
        "drr bench, {}, on {} MPI ranks; rank 0: {}",
        report.date,
        n,
        host_name()
    ));
    for d in &report.devices {
        say(&format!("  {d}"));
    }
    for (wanted, section) in [
        (opts.accuracy, "accuracy"),
        (opts.embedded, "loop"),
        (opts.peer, "peer"),
    ] {
        if wanted {
            let why = format!(
                "{section}: skipped under mpirun (it measures one process on one host's devices; run `drr bench --only {section}` without mpirun)"
            );
            say(&format!("note: {why}"));
            report.not_run.push(why);
        }
    }
    if !opts.throughput {
        return Ok((me == 0).then_some(report));
    }
    if me == 0 {
        make_trace_dir(opts)?;
    }
    throughput_header(opts, &mut say);
    let views = sweep(opts.detector, opts.angles.max(1));
    for (si, &size) in opts.sizes.iter().enumerate() {
        let last = si + 1 == opts.sizes.len();
        let name = size_name(size);
        // Every rank holds the whole phantom: a size one rank cannot hold is skipped by all.
        let short = gather::<Option<String>, _, _>(
            &mut comm,
            &host_memory_short(size),
            slow,
            "checking host memory",
        )?;
        if let Some((r, why)) = short
            .iter()
            .enumerate()
            .find_map(|(r, w)| w.as_ref().map(|w| (r, w)))
        {
            let reason = format!("rank {r}: {why}");
            say(&format!("{name:<16} skipped: {reason}"));
            report.skipped.push(Skipped {
                size,
                devices: "all".into(),
                reason,
            });
            continue;
        }
        let (volume, samples) = build_phantom(size, &views[0], opts, &mut say);
        for policy in policies(total) {
            let trace = opts
                .trace_dir
                .as_ref()
                .filter(|_| last)
                .map(|d| d.join(format!("trace-{name}-{n}ranks-{policy}.json")));
            let (row, back) = throughput_ranks(
                exec,
                devices,
                policy,
                &volume,
                &views,
                opts,
                compositing,
                trace.as_deref(),
                comm,
            )?;
            comm = back;
            if let Some(mut row) = row {
                row.samples_per_frame = samples;
                row.gsamples_per_s = samples * row.fps.median / 1e9;
                print_row(&row, &mut say);
                report.throughput.push(row);
            }
        }
    }
    Ok((me == 0).then_some(report))
}

/// Every rank's `mine`, in rank order.
fn gather<V: serde::de::DeserializeOwned, M: Serialize, T: Transport>(
    comm: &mut Comm<T>,
    mine: &M,
    timeout: std::time::Duration,
    what: &str,
) -> Result<Vec<V>, ClusterError> {
    let bytes = serde_json::to_vec(mine).map_err(|e| ClusterError::Protocol(e.to_string()))?;
    comm.all_gather(bytes, timeout, what)?
        .iter()
        .map(|b| {
            serde_json::from_slice(b).map_err(|e| ClusterError::Protocol(format!("{what}: {e}")))
        })
        .collect()
}

/// What a rank measured in a configuration, in the whole cluster's device labels.
#[derive(Serialize, Deserialize)]
struct RankPart {
    memory: Vec<(String, u64)>,
    nodes: Vec<NodeShare>,
    busy: Vec<(String, u64)>,
}

/// One policy over every rank's devices (all ranks call it); the row comes back on rank 0.
#[allow(clippy::too_many_arguments)]
fn throughput_ranks<B: Backend, T: Transport>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    policy: &str,
    volume: &Arc<Volume>,
    views: &[Projection],
    opts: &BenchOptions,
    compositing: Compositing,
    trace: Option<&Path>,
    comm: Comm<T>,
) -> Result<(Option<ThroughputRow>, Comm<T>), ClusterError> {
    let text = throughput_graph(policy, opts);
    let graph = crate::parse_graph("bench", &text)?;
    let t = Instant::now();
    let setup = ClusterSetup {
        max_detector: opts.detector,
        devices: Some(devices),
        compositing,
        trace: trace.is_some(),
        ..ClusterSetup::default()
    };
    let mut c = ClusterRenderer::new(
        exec,
        &graph,
        ClusterVolume::Whole(volume.clone()),
        setup,
        comm,
    )?;
    let upload_s = t.elapsed().as_secs_f64();
    let me = c.rank();
    let slow = c.comm().timeout.max(crate::cluster::SETUP_TIMEOUT);
    let t = Instant::now();
    c.render_view(&View::new(views[0]))?;
    // Rank 0's warm-up frame sets the budget for every rank.
    let stride = budget_stride(t.elapsed().as_secs_f64(), views.len(), opts);
    let stride = gather::<usize, _, _>(c.comm(), &stride, slow, "agreeing on the views")?[0];
    let chosen: Vec<&Projection> = views.iter().step_by(stride.max(1)).collect();
    let (mut times, mut frames, mut stats) = (Vec::new(), Vec::new(), Vec::new());
    for p in &chosen {
        let t = Instant::now();
        let f = c.render_view(&View::new(**p))?;
        times.push(t.elapsed().as_secs_f64());
        let mut local = f.local;
        local.output = drr_engine::HostBuf::zeroed(0);
        frames.push(local);
        stats.extend(f.stats);
    }
    if let Some(path) = trace {
        c.write_trace(path)?;
    }
    let share = c.share().clone();
    let names: std::collections::HashMap<String, String> = share
        .local
        .iter()
        .zip(&share.devices)
        .filter_map(|(l, g)| {
            Some((
                devices.iter().find(|d| Some(d.id) == *l)?.label(),
                g.label(),
            ))
        })
        .collect();
    let name = |l: &str| {
        names
            .get(l)
            .cloned()
            .unwrap_or_else(|| format!("{l} (rank {me})"))
    };
    let plan = c.renderer().plan();
    let records: Vec<_> = frames.iter().map(|f| f.into()).collect();
    let prof = profile(plan, &records);
    let part = RankPart {
        memory: plan
            .resident_by_device()
            .into_iter()
            .map(|(id, b)| (name(&plan.device(id).map_or("?".into(), |d| d.label())), b))
            .collect(),
        nodes: prof
            .rows
            .iter()
            .map(|r| NodeShare {
                device: name(&r.device),
                node: r.node.clone(),
                share: r.share,
            })
            .collect(),
        busy: prof
            .devices
            .iter()
            .filter(|d| d.placement.device().is_some())
            .map(|d| (name(&d.device), d.busy_ns))
            .collect(),
    };
    let parts = gather::<RankPart, _, _>(c.comm(), &part, slow, "collecting the results")?;
    let device_ranks: Vec<(String, usize)> = share
        .devices
        .iter()
        .enumerate()
        .map(|(g, d)| {
            (
                d.label(),
                c.device_ranges()
                    .iter()
                    .position(|r| r.contains(&g))
                    .unwrap_or(0),
            )
        })
        .collect();
    let bricks = c.ranks().iter().map(|r| r.parts.len()).sum();
    let rebalances = c.rebalances();
    let n = c.size();
    let comm = c.into_comm();
    if me != 0 {
        return Ok((None, comm));
    }
    let busy: Vec<(String, u64)> = parts.iter().flat_map(|p| p.busy.clone()).collect();
    let all_busy: f64 = busy.iter().map(|(_, b)| *b as f64).sum();
    let ms = |f: &dyn Fn(&crate::cluster::CompositeStats) -> u64| {
        Stats::of(&stats.iter().map(|s| f(s) as f64 / 1e6).collect::<Vec<_>>())
    };
    let mut note = budget_note(chosen.len(), views.len(), opts);
    if rebalances > 0 {
        note = [note, format!("re-split {rebalances} times")]
            .into_iter()
            .filter(|s| !s.is_empty())
            .collect::<Vec<_>>()
            .join("; ");
    }
    let cost = ClusterCost {
        ranks: n,
        device_ranks,
        scheme: stats
            .first()
            .map_or("?".into(), |s| format!("{:?}", s.scheme)),
        composite_ms: ms(&|s| s.composite_ns),
        exchange_ms: ms(&|s| s.exchange_ns).median,
        sum_ms: ms(&|s| s.sum_ns).median,
        collect_ms: ms(&|s| s.collect_ns).median,
        kib_in: Stats::of(
            &stats
                .iter()
                .map(|s| s.bytes_in as f64 / 1024.0)
                .collect::<Vec<_>>(),
        )
        .median,
    };
    let row = ThroughputRow {
        size: volume.dims,
        devices: label(&share.devices),
        policy: policy.to_string(),
        views: chosen.len(),
        fps: Stats::of(&times.iter().map(|s| 1.0 / s).collect::<Vec<_>>()),
        frame_ms: Stats::of(&times.iter().map(|s| s * 1e3).collect::<Vec<_>>()),
        overlapped_fps: None,
        overlapped_view_fps: None,
        upload_s,
        memory_bytes: parts.iter().flat_map(|p| p.memory.clone()).collect(),
        nodes: parts.iter().flat_map(|p| p.nodes.clone()).collect(),
        device_share: busy
            .into_iter()
            .map(|(d, b)| {
                (
                    d,
                    if all_busy > 0.0 {
                        b as f64 / all_busy
                    } else {
                        0.0
                    },
                )
            })
            .collect(),
        bricks,
        samples_per_frame: 0.0,
        gsamples_per_s: 0.0,
        note,
        mpi: Some(cost),
    };
    Ok((Some(row), comm))
}

/// Samples a sampled march evaluates for `p` (those whose voxel block holds non-air), counted
/// on every 4th pixel of each axis and scaled up: what the device must fetch per frame.
pub fn estimate_samples(volume: &Volume, p: &Projection, step_voxels: f32) -> f64 {
    const B: usize = 8;
    let d = volume.dims;
    let nb = [d[0].div_ceil(B), d[1].div_ceil(B), d[2].div_ceil(B)];
    let mut occupied = vec![false; nb[0] * nb[1] * nb[2]];
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                // HU above air, or any attenuation once converted.
                let v = volume.data[(z * d[1] + y) * d[0] + x];
                let air = if volume.units == crate::volume::Units::Hounsfield {
                    -1000.0
                } else {
                    0.0
                };
                if v > air {
                    occupied[((z / B) * nb[1] + y / B) * nb[0] + x / B] = true;
                }
            }
        }
    }
    let to_index = volume.index_from_world();
    let step_mm = step_voxels as f64 * volume.grid().min_spacing_mm();
    let world = volume.world_from_index();
    let sub = 4;
    let mut count = 0f64;
    for r in (0..p.rows).step_by(sub) {
        for c in (0..p.cols).step_by(sub) {
            let (o_w, d_w, t_end) = reference::pixel_ray(p, r, c, volume);
            let o = to_index.apply(o_w);
            let dir = to_index.linear(d_w);
            let len_mm = crate::geometry::norm(world.linear(dir));
            let dt = step_mm / len_mm;
            let mut t = 0.5 * dt;
            while t < t_end {
                let q = [o[0] + t * dir[0], o[1] + t * dir[1], o[2] + t * dir[2]];
                if (0..3).all(|k| q[k] >= 0.0 && q[k] < d[k] as f64) {
                    let b = [0, 1, 2].map(|k| q[k] as usize / B);
                    if occupied[(b[2] * nb[1] + b[1]) * nb[0] + b[0]] {
                        count += 1.0;
                    }
                }
                t += dt;
            }
        }
    }
    count * (sub * sub) as f64
}

/// Max |a - b|, RMS(a - b) / RMS(b) and PSNR (peak of b over RMS(a - b)).
pub fn errors(ours: &[f32], truth: &[f64]) -> (f64, f64, f64) {
    let n = truth.len().max(1) as f64;
    let (mut max_abs, mut sq, mut ref_sq, mut peak) = (0f64, 0f64, 0f64, 0f64);
    for (&a, &b) in ours.iter().zip(truth) {
        let d = a as f64 - b;
        max_abs = max_abs.max(d.abs());
        sq += d * d;
        ref_sq += b * b;
        peak = peak.max(b.abs());
    }
    let rms = (sq / n).sqrt();
    let rms_rel = if ref_sq > 0.0 {
        rms / (ref_sq / n).sqrt()
    } else {
        0.0
    };
    let psnr = if rms > 0.0 {
        20.0 * (peak / rms).log10()
    } else {
        f64::INFINITY
    };
    (max_abs, rms_rel, psnr)
}

/// The f64 exact reference, rows in parallel.
fn exact_reference(volume: &Volume, p: &Projection) -> Vec<f64> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(p.rows.max(1));
    let rows_per = p.rows.div_ceil(threads);
    let mut out = vec![0f64; p.rows * p.cols];
    std::thread::scope(|s| {
        for (k, chunk) in out.chunks_mut(rows_per * p.cols).enumerate() {
            s.spawn(move || {
                let r0 = (k * rows_per) as f64;
                let pixel00_in_world = crate::geometry::add(
                    p.pixel00_in_world,
                    crate::geometry::scale(p.row_step_in_world, r0),
                );
                let sub = Projection {
                    rows: chunk.len() / p.cols,
                    pixel00_in_world,
                    ..*p
                };
                chunk.copy_from_slice(&reference::exact(volume, &sub));
            });
        }
    });
    out
}

fn accuracy<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    report: &mut BenchReport,
    out: &mut dyn FnMut(&str),
) -> Result<(), DrrError> {
    // One device set: the first GPU if any (where speed matters most), else all devices.
    let set: Vec<DeviceInfo> = match devices.iter().find(|d| d.kind == DeviceKind::Gpu) {
        Some(g) => vec![g.clone()],
        None => devices.to_vec(),
    };
    let (n, det) = if opts.quick { (96, 96) } else { (256, 256) };
    let detector = [det, det];
    let angles = [0.0, 30.0, 75.0, 120.0];
    let views: Vec<Projection> = angles
        .iter()
        .map(|&a| {
            ConeBeam {
                dim: detector,
                gantry_angle_deg: a,
                ..ConeBeam::default()
            }
            .projection()
        })
        .collect();
    out(&format!(
        "\n2. Speed/accuracy on {} ({}x{} detector, {} views): error against float64 references",
        label(&set),
        det,
        det,
        views.len()
    ));
    out("   body: the phantom in 1/mm against the exact radiological path of its voxels (f64);");
    out(
        "   ellipsoids: 3D Shepp-Logan voxelised (4x supersampled) against its analytic line integrals.",
    );
    out(&format!(
        "{:<11} {:<12} {:>6} {:<8} {:>9} {:>11} {:>10} {:>8}",
        "scene", "model", "step", "storage", "fps", "max |err|", "RMS rel", "PSNR dB"
    ));
    let body = Arc::new(phantom::body([n, n, n * 2 / 5]).mu_from_hu(MU_WATER as f32));
    let body_ref: Vec<Vec<f64>> = views.iter().map(|p| exact_reference(&body, p)).collect();
    let e = phantom::shepp_logan_3d(150.0);
    let ell = Arc::new(phantom::voxelize(&e, [n, n, n], [320.0 / n as f64; 3], 4));
    let ell_ref: Vec<Vec<f64>> = views
        .iter()
        .map(|p| phantom::analytic_projection(&e, p))
        .collect();
    let storages = ["F32", "I16", "F16"];
    for (scene, volume, truth) in [("body", &body, &body_ref), ("ellipsoids", &ell, &ell_ref)] {
        for (model, down) in [
            ("Exact", 1),
            ("Trilinear", 1),
            ("Nearest", 1),
            ("Trilinear", 2),
        ] {
            let steps: &[f32] = match (model, down) {
                ("Exact", _) => &[1.0],
                (_, 1) => &[0.25, 0.5, 1.0, 2.0],
                _ => &[0.5, 1.0],
            };
            for &step in steps {
                for storage in &storages {
                    let text = graph_text_with(
                        "Auto",
                        model,
                        step,
                        storage,
                        false,
                        Layout {
                            downsample: down,
                            ..Layout::default()
                        },
                    );
                    let g = Arc::new(crate::parse_graph("bench", &text)?);
                    let setup = Setup {
                        max_detector: detector,
                        devices: Some(&set),
                        ..Setup::default()
                    };
                    let mut r = Renderer::with(exec, g, volume.clone(), setup)?;
                    r.render(&views[0])?;
                    let (mut max_abs, mut rms_rel, mut psnr, mut secs) =
                        (0f64, 0f64, f64::INFINITY, 0f64);
                    for (p, t) in views.iter().zip(truth.iter()) {
                        let start = Instant::now();
                        let img = r.render(p)?;
                        secs += start.elapsed().as_secs_f64();
                        let (a, b, c) = errors(&img.data, t);
                        max_abs = max_abs.max(a);
                        rms_rel = rms_rel.max(b);
                        psnr = psnr.min(c);
                    }
                    let fps = views.len() as f64 / secs;
                    let step_voxels = (model != "Exact").then_some(step);
                    let step_txt = step_voxels.map_or("cells".to_string(), |s| format!("{s}"));
                    let model = if down > 1 {
                        format!("{model}/{down}")
                    } else {
                        model.to_string()
                    };
                    out(&format!(
                        "{scene:<11} {model:<12} {step_txt:>6} {storage:<8} {fps:>9.1} {max_abs:>11.3e} {rms_rel:>10.2e} {psnr:>8.1}"
                    ));
                    report.accuracy.push(AccuracyRow {
                        scene: scene.into(),
                        model,
                        step_voxels,
                        storage: storage.to_string(),
                        devices: label(&set),
                        fps,
                        max_abs,
                        rms_rel,
                        psnr_db: psnr,
                    });
                }
            }
        }
    }
    out(
        "   (errors: worst view; exact mode's error on the body is float32 rounding, the others' include their model;",
    );
    out("    Trilinear/2: the volume averaged 2x2x2 first, step in coarse voxels)");
    Ok(())
}

fn ncc(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().max(1) as f64;
    let (ma, mb) = (
        a.iter().map(|&v| v as f64).sum::<f64>() / n,
        b.iter().map(|&v| v as f64).sum::<f64>() / n,
    );
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x as f64 - ma, y as f64 - mb);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    if aa > 0.0 && bb > 0.0 {
        ab / (aa * bb).sqrt()
    } else {
        0.0
    }
}

fn embedded<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    out: &mut dyn FnMut(&str),
) -> Result<LoopReport, DrrError> {
    let set: Vec<DeviceInfo> = match devices.iter().find(|d| d.kind == DeviceKind::Gpu) {
        Some(g) => vec![g.clone()],
        None => devices.to_vec(),
    };
    let n = if opts.quick { 128 } else { 256 };
    let det = if opts.quick { [128, 128] } else { [256, 256] };
    let poses = if opts.quick {
        opts.poses.min(200)
    } else {
        opts.poses
    };
    out(&format!(
        "\n3. Embedded loop: {poses} poses through Renderer::render_posed on {}, {n}x{n}x{} body, {}x{} detector",
        label(&set),
        n * 2 / 5,
        det[0],
        det[1]
    ));
    let volume = Arc::new(phantom::body([n, n, n * 2 / 5]));
    let g = Arc::new(crate::parse_graph(
        "bench",
        &graph_text("Auto", opts.model, opts.step_voxels, opts.storage, true),
    )?);
    let mut r = Renderer::with(
        exec,
        g,
        volume,
        Setup {
            max_detector: det,
            devices: Some(&set),
            ..Setup::default()
        },
    )?;
    let view = ConeBeam {
        dim: det,
        gantry_angle_deg: 90.0,
        ..ConeBeam::default()
    }
    .projection();
    let target = r.render_posed(
        &view,
        &Pose {
            rotation_deg: [2.0, -1.0, 3.0],
            ..Pose::default()
        },
    )?;
    // A deterministic walk of small rotations and translations, as an optimiser's trials.
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let (mut times, mut overhead) = (Vec::with_capacity(poses), Vec::with_capacity(poses));
    let (mut first, mut best) = (0f64, f64::NEG_INFINITY);
    let total = Instant::now();
    for k in 0..poses {
        let pose = Pose {
            rotation_deg: [8.0 * rnd(), 8.0 * rnd(), 8.0 * rnd()],
            translation_mm: [10.0 * rnd(), 10.0 * rnd(), 10.0 * rnd()],
            centre_mm: None,
        };
        let t = Instant::now();
        let v = crate::vocab::View {
            projection: view,
            world_from_volume: pose.world_from_volume(r.volume().centre_mm()),
        };
        let (img, frame) = r.render_view_frame(&v)?;
        let wall = t.elapsed().as_secs_f64() * 1e3;
        let s = ncc(&img.data, &target.data);
        if k == 0 {
            first = s;
        }
        best = best.max(s);
        times.push(wall);
        overhead.push((wall - busiest_device_ms(&frame)).max(0.0));
    }
    let fps = poses as f64 / total.elapsed().as_secs_f64();
    let rep = LoopReport {
        poses,
        devices: label(&set),
        fps,
        frame_ms: Stats::of(&times),
        overhead_ms: Stats::of(&overhead),
        ncc_first: first,
        ncc_best: best,
    };
    out(&format!(
        "   {:.1} poses/s; frame {:.3} ms median ({:.3}..{:.3}); overhead beyond device time {:.3} ms median; NCC first {:.4}, best {:.4}",
        rep.fps,
        rep.frame_ms.median,
        rep.frame_ms.min,
        rep.frame_ms.max,
        rep.overhead_ms.median,
        rep.ncc_first,
        rep.ncc_best
    ));
    Ok(rep)
}

/// The busiest device's summed command time in a frame (ms).
fn busiest_device_ms(frame: &Frame) -> f64 {
    let mut by: std::collections::HashMap<usize, u64> = std::collections::HashMap::new();
    for r in &frame.records {
        if let (drr_engine::Queue::Device(d, _), Some(t)) = (r.queue, &r.device) {
            *by.entry(d.0).or_default() += t.end_ns.saturating_sub(t.start_ns);
        }
    }
    by.values().copied().max().unwrap_or(0) as f64 / 1e6
}

fn plastimatch_version() -> Option<String> {
    let o = Command::new("plastimatch").arg("--version").output().ok()?;
    o.status
        .success()
        .then(|| String::from_utf8_lossy(&o.stdout).trim().to_string())
}

/// Runs `plastimatch drr` over the sweep; returns the median time per frame after the first
/// (from the arrival of its per-frame lines, line-buffered) and its images (x10: it writes
/// sum(length x mu) / 10).
fn run_plastimatch(
    volume_path: &Path,
    dir: &Path,
    algorithm: &str,
    detector: [usize; 2],
    angles: usize,
) -> Result<(f64, Vec<Vec<f32>>), String> {
    let prefix = dir.join(format!("{algorithm}_"));
    let [rows, cols] = detector;
    let mut cmd = Command::new("stdbuf");
    cmd.args([
        "-oL",
        "plastimatch",
        "drr",
        "-A",
        "cpu",
        "-i",
        algorithm,
        "-P",
        "none",
        "-t",
        "pfm",
    ])
    .args([
        "--sad",
        "1000",
        "--sid",
        "1500",
        "-r",
        &format!("{cols} {rows}"),
        "-z",
        "600 600",
    ])
    .args([
        "-c",
        &format!(
            "{} {}",
            (cols as f64 - 1.0) / 2.0,
            (rows as f64 - 1.0) / 2.0
        ),
    ])
    .args([
        "-y",
        "0",
        "-a",
        &angles.to_string(),
        "-N",
        &format!("{}", 360.0 / angles as f64),
    ])
    .args([
        "-O",
        &prefix.display().to_string(),
        &volume_path.display().to_string(),
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("cannot start plastimatch through stdbuf: {e}"))?;
    let stdout = child.stdout.take().ok_or("no stdout")?;
    let mut marks = Vec::new();
    for line in BufReader::new(stdout).lines() {
        let line = line.map_err(|e| e.to_string())?;
        if line.starts_with("Rendering DRR") || line.starts_with("Total time") {
            marks.push(Instant::now());
        }
    }
    let status = child.wait().map_err(|e| e.to_string())?;
    if !status.success() {
        return Err(format!("plastimatch exited with {status}"));
    }
    let frames: Vec<f64> = marks
        .windows(2)
        .skip(1)
        .map(|w| (w[1] - w[0]).as_secs_f64() * 1e3)
        .collect();
    let mut images = Vec::with_capacity(angles);
    for k in 0..angles {
        let path = dir.join(format!("{algorithm}_{k:04}.pfm"));
        let (r, c, data) = read_pfm(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        if (r, c) != (rows, cols) {
            return Err(format!(
                "{}: {r}x{c}, expected {rows}x{cols}",
                path.display()
            ));
        }
        images.push(data.into_iter().map(|v| 10.0 * v).collect());
    }
    Ok((Stats::of(&frames).median, images))
}

/// A PFM image as plastimatch writes it (little-endian, rows top first).
fn read_pfm(path: &Path) -> Result<(usize, usize, Vec<f32>), String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let mut ends = bytes
        .iter()
        .enumerate()
        .filter(|(_, b)| **b == b'\n')
        .map(|(i, _)| i);
    let (_, l2, l3) = (ends.next(), ends.next(), ends.next());
    let (Some(l2), Some(l3)) = (l2, l3) else {
        return Err("not a PFM header".into());
    };
    let header = std::str::from_utf8(&bytes[..l3]).map_err(|e| e.to_string())?;
    let dims: Vec<usize> = header[..l2]
        .lines()
        .nth(1)
        .unwrap_or("")
        .split_whitespace()
        .filter_map(|v| v.parse().ok())
        .collect();
    let [cols, rows] = dims[..] else {
        return Err("PFM size line".into());
    };
    let data = &bytes[l3 + 1..];
    if data.len() < rows * cols * 4 {
        return Err(format!(
            "PFM holds {} bytes, {rows}x{cols} floats need {}",
            data.len(),
            rows * cols * 4
        ));
    }
    Ok((
        rows,
        cols,
        data.chunks_exact(4)
            .take(rows * cols)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    ))
}

fn peer<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    report: &mut BenchReport,
    out: &mut dyn FnMut(&str),
) -> Result<(), DrrError> {
    // A plastimatch-class CT: 512 x 512 x 133 voxels, 500 mm field of view.
    let dims = if opts.quick {
        [256, 256, 67]
    } else {
        [512, 512, 133]
    };
    let angles = if opts.quick {
        8
    } else {
        opts.angles.clamp(2, 36)
    };
    out(&format!(
        "\n4. Against plastimatch drr on this machine: {}x{}x{} body in 1/mm, {}x{} detector, {angles} views, time per frame after the first, in one process each",
        dims[0], dims[1], dims[2], opts.detector[0], opts.detector[1]
    ));
    let Some(version) = plastimatch_version() else {
        let why = "plastimatch is not installed (Debian: apt-get install plastimatch)".to_string();
        out(&format!("   skipped: {why}"));
        report.peer_skipped = Some(why);
        return Ok(());
    };
    out(&format!("   {version}"));
    let volume = Arc::new(phantom::body(dims).mu_from_hu(MU_WATER as f32));
    let dir = tempfile_dir()?;
    let path = dir.join("body.mha");
    crate::io::metaimage::write(&path, &volume, false).map_err(|e| DrrError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    let views = sweep(opts.detector, angles);
    // The CPU devices: plastimatch runs on the CPU, so the comparison is CPU against CPU.
    let cpus: Vec<DeviceInfo> = devices
        .iter()
        .filter(|d| d.kind == DeviceKind::Cpu)
        .cloned()
        .collect();
    let set = if cpus.is_empty() {
        devices.to_vec()
    } else {
        cpus
    };
    for (ours, model, step, theirs) in [
        ("exact", "Exact", 1.0f32, "exact"),
        ("trilinear 1 voxel", "Trilinear", 1.0, "uniform"),
    ] {
        let (their_ms, their_images) =
            match run_plastimatch(&path, &dir, theirs, opts.detector, angles) {
                Ok(v) => v,
                Err(e) => {
                    out(&format!("   plastimatch -i {theirs} failed: {e}"));
                    report.peer_skipped = Some(e);
                    continue;
                }
            };
        let g = Arc::new(crate::parse_graph(
            "bench",
            &graph_text("Auto", model, step, "F32", false),
        )?);
        let setup = Setup {
            max_detector: opts.detector,
            devices: Some(&set),
            ..Setup::default()
        };
        let mut r = Renderer::with(exec, g, volume.clone(), setup)?;
        r.render(&views[0])?;
        let mut times = Vec::new();
        let (mut worst_max, mut worst_rms) = (0f64, 0f64);
        for (p, theirs_img) in views.iter().zip(&their_images) {
            let t = Instant::now();
            let img = r.render(p)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            let peak = img.max().max(1e-30) as f64;
            let (mut m, mut sq) = (0f64, 0f64);
            for (&a, &b) in img.data.iter().zip(theirs_img) {
                let d = (a - b) as f64;
                m = m.max(d.abs());
                sq += d * d;
            }
            worst_max = worst_max.max(m / peak);
            worst_rms = worst_rms.max((sq / img.data.len() as f64).sqrt() / peak);
        }
        let our_ms = Stats::of(&times[1.min(times.len() - 1)..]).median;
        let row = PeerRow {
            ours: ours.into(),
            theirs: format!("-i {theirs}"),
            devices: label(&set),
            our_frame_ms: our_ms,
            their_frame_ms: their_ms,
            speedup: their_ms / our_ms,
            max_rel_diff: worst_max,
            rms_rel_diff: worst_rms,
        };
        out(&format!(
            "   drr {:<18} {:>8.1} ms/frame on {}   plastimatch {:<11} {:>8.1} ms/frame   ratio {:>5.2}x   images differ by {:.1e} max, {:.1e} RMS (of the peak)",
            row.ours,
            row.our_frame_ms,
            row.devices,
            row.theirs,
            row.their_frame_ms,
            row.speedup,
            row.max_rel_diff,
            row.rms_rel_diff
        ));
        report.peer.push(row);
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn tempfile_dir() -> Result<std::path::PathBuf, DrrError> {
    let dir = std::env::temp_dir().join(format!("drr-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| DrrError::Io {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    Ok(dir)
}

fn today() -> String {
    Command::new("date")
        .arg("+%Y-%m-%d")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

fn host_name() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores")
}
