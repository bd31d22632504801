//! Section 5, registration sizes: small detectors (`--detector`, 128² to 512²) on a CT-like
//! volume (512x512x133, the body filling most of the grid, noise-level texture: far less air
//! to skip than the body phantom), a registration population of nearby poses. Per size: setup
//! time and peak host memory, one view at a time (fps, and the fixed cost of a frame: its wall
//! time minus its march kernels), two frames in flight, and batches of `--batch` views marched
//! in one launch per brick (`Renderer::render_batches`).

use std::sync::Arc;
use std::time::Instant;

use drr::engine::{Backend, DeviceInfo, DeviceKind, Executor, Frame};
use drr::geometry::{ConeBeam, Pose};
use drr::render::{DrrError, Renderer, Setup};
use drr::vocab::{Drr, View};
use drr::volume::Volume;
use serde::Serialize;

use super::options::BenchOptions;
use super::pipeline::Pipeline;
use super::report::{Stats, label};

/// One detector size's results.
#[derive(Clone, Debug, Serialize)]
pub struct RegistrationRow {
    pub volume: [usize; 3],
    pub detector: [usize; 2],
    pub devices: String,
    pub step_voxels: f32,
    pub views: usize,
    /// Renderer::with to ready (bricks uploaded, pre-filters run), and the process's peak
    /// resident memory after it.
    pub setup_s: f64,
    pub peak_rss_bytes: Option<u64>,
    /// One view a frame, each waited for.
    pub single_fps: f64,
    pub frame_us: Stats,
    /// A frame's wall time minus its march kernels (the busiest device's).
    pub fixed_us: Stats,
    /// One view a frame, two frames in flight.
    pub in_flight_fps: f64,
    /// Batches of `batch` views a frame, two in flight.
    pub batch: usize,
    pub batch_views_per_s: f64,
    /// A batch frame's wall time minus its march kernels, per view.
    pub batch_fixed_us_per_view: Stats,
}

/// `n` poses of a registration population: rotations within +-5 degrees and translations
/// within +-10 mm of the start, deterministic.
fn population(n: usize, det: [usize; 2], volume: &Volume) -> Vec<View> {
    let projection = ConeBeam {
        dim: det,
        gantry_angle_deg: 90.0,
        ..ConeBeam::default()
    }
    .projection();
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    (0..n)
        .map(|_| {
            let pose = Pose {
                rotation_deg: [10.0 * rnd(), 10.0 * rnd(), 10.0 * rnd()],
                translation_mm: [20.0 * rnd(), 20.0 * rnd(), 20.0 * rnd()],
                centre_mm: None,
            };
            View {
                projection,
                world_from_volume: pose.world_from_volume(volume.centre_mm()),
            }
        })
        .collect()
}

/// The busiest device's march kernel time in a frame (us).
fn march_us(frame: &Frame<Drr>) -> f64 {
    drr::calibration::march_time_by_device(frame)
        .iter()
        .map(|x| x.1)
        .max()
        .unwrap_or(0) as f64
        / 1e3
}

/// The process's peak resident memory (Linux's VmHWM).
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Runs the section on the first GPU (else every device).
pub fn registration<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    out: &mut dyn FnMut(&str),
) -> Result<Vec<RegistrationRow>, DrrError> {
    let set: Vec<DeviceInfo> = match devices.iter().find(|d| d.kind == DeviceKind::Gpu) {
        Some(g) => vec![g.clone()],
        None => devices.to_vec(),
    };
    let dims = opts.ct_size;
    let t = Instant::now();
    let volume = Arc::new(drr::phantom::ct_like(dims));
    out(&format!(
        "\n5. Registration sizes: CT-like {}x{}x{} (HU, built in {:.1} s), {:?} step {} voxel(s), {:?}, on {}; poses within +-5 deg, +-10 mm",
        dims[0],
        dims[1],
        dims[2],
        t.elapsed().as_secs_f64(),
        opts.model,
        opts.step_voxels,
        opts.storage,
        label(&set)
    ));
    out(&format!(
        "{:<9} {:>7} {:>8} {:>9} {:>10} {:>10} {:>10} {:>12} {:>11} {:>12}",
        "detector",
        "setup s",
        "peak MiB",
        "1-view fps",
        "frame us",
        "fixed us",
        "2 in flight",
        "batch v/s",
        "(batch)",
        "fixed us/view"
    ));
    let graph =
        Arc::new(Pipeline::march(opts.model, opts.step_voxels, opts.storage, true).graph()?);
    let mut rows = Vec::new();
    for &det in &opts.detectors {
        let t = Instant::now();
        let mut r = Renderer::with(
            exec,
            graph.clone(),
            volume.clone(),
            Setup {
                max_detector: det,
                max_batch: opts.batch,
                devices: Some(&set),
                ..Setup::default()
            },
        )?;
        let setup_s = t.elapsed().as_secs_f64();
        let peak_rss_bytes = peak_rss_bytes();
        let views = population(opts.registration_views, det, &volume);
        // Warm-up: kernels build on first use; the first frames beside others make the twins.
        r.render_view_frame(&views[0])?;
        r.render_views(&views[..views.len().min(3)], |_, _, _| Ok(()))?;
        r.render_batches(&views[..views.len().min(2 * r.max_batch())], |_, _, _| {
            Ok(())
        })?;
        // One view a frame, each waited for.
        let (mut frame_us, mut fixed_us) = (Vec::new(), Vec::new());
        let t = Instant::now();
        for v in &views {
            let t = Instant::now();
            let (_, f) = r.render_view_frame(v)?;
            let us = t.elapsed().as_secs_f64() * 1e6;
            frame_us.push(us);
            fixed_us.push((us - march_us(&f)).max(0.0));
        }
        let single_fps = views.len() as f64 / t.elapsed().as_secs_f64();
        let t = Instant::now();
        r.render_views(&views, |_, _, _| Ok(()))?;
        let in_flight_fps = views.len() as f64 / t.elapsed().as_secs_f64();
        // Batches, each waited for: the fixed cost per view. Then two in flight: views/s.
        let mut batch_fixed = Vec::new();
        for chunk in views.chunks(r.max_batch()) {
            let t = Instant::now();
            let (_, f) = r.render_batch_frame(chunk)?;
            let us = t.elapsed().as_secs_f64() * 1e6;
            batch_fixed.push((us - march_us(&f)).max(0.0) / chunk.len() as f64);
        }
        let t = Instant::now();
        r.render_batches(&views, |_, _, _| Ok(()))?;
        let batch_views_per_s = views.len() as f64 / t.elapsed().as_secs_f64();
        let row = RegistrationRow {
            volume: dims,
            detector: det,
            devices: label(&set),
            step_voxels: opts.step_voxels,
            views: views.len(),
            setup_s,
            peak_rss_bytes,
            single_fps,
            frame_us: Stats::of(&frame_us),
            fixed_us: Stats::of(&fixed_us),
            in_flight_fps,
            batch: r.max_batch(),
            batch_views_per_s,
            batch_fixed_us_per_view: Stats::of(&batch_fixed),
        };
        out(&format!(
            "{:<9} {:>7.2} {:>8} {:>10.1} {:>10.0} {:>10.0} {:>11.1} {:>12.1} {:>11} {:>12.0}",
            format!("{}x{}", det[0], det[1]),
            row.setup_s,
            row.peak_rss_bytes
                .map_or("?".into(), |b| (b >> 20).to_string()),
            row.single_fps,
            row.frame_us.median,
            row.fixed_us.median,
            row.in_flight_fps,
            row.batch_views_per_s,
            format!("K={}", row.batch),
            row.batch_fixed_us_per_view.median
        ));
        rows.push(row);
    }
    Ok(rows)
}
