//! Section 3, the embedded loop: a registration-style run of poses through the library, the
//! bricks resident and only the rays moving, each image scored against a target.

use std::sync::Arc;
use std::time::Instant;

use drr::engine::{Backend, DeviceInfo, DeviceKind, Executor, Frame};
use drr::geometry::{ConeBeam, Pose};
use drr::phantom;
use drr::render::{DrrError, Renderer, Setup};
use drr::vocab::{Drr, View};

use super::options::BenchOptions;
use super::pipeline::Pipeline;
use super::report::{LoopReport, Stats, label};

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

/// Runs the section on the first GPU (else every device).
pub fn embedded<B: Backend>(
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
    let g = Arc::new(Pipeline::march(opts.model, opts.step_voxels, opts.storage, true).graph()?);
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
        let v = View {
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
fn busiest_device_ms(frame: &Frame<Drr>) -> f64 {
    let mut by: std::collections::HashMap<usize, u64> = std::collections::HashMap::new();
    for r in &frame.records {
        if let (drr::engine::Queue::Device(d, _), Some(t)) = (r.queue, &r.device) {
            *by.entry(d.0).or_default() += t.end_ns.saturating_sub(t.start_ns);
        }
    }
    by.values().copied().max().unwrap_or(0) as f64 / 1e6
}
