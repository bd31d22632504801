//! Section 2, speed against accuracy: every ray model, step and storage on two scenes, each
//! against a float64 reference (the exact radiological path of the body phantom's voxels, the
//! analytic line integrals of ellipsoids).

use std::sync::Arc;
use std::time::Instant;

use drr::brick::Model;
use drr::engine::{Backend, DeviceInfo, DeviceKind, Executor};
use drr::geometry::{ConeBeam, Projection};
use drr::render::{DrrError, Renderer, Setup};
use drr::vocab::Storage;
use drr::volume::Volume;
use drr::{phantom, reference};

use super::options::{BenchOptions, Layout, MU_WATER};
use super::pipeline::Pipeline;
use super::report::{AccuracyRow, BenchReport, label};

/// Max |a - b|, RMS(a - b) / RMS(b) and PSNR (peak of b over RMS(a - b)).
fn errors(ours: &[f32], truth: &[f64]) -> (f64, f64, f64) {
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
                let pixel00_in_world = drr::geometry::add(
                    p.pixel00_in_world,
                    drr::geometry::scale(p.row_step_in_world, r0),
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

/// Runs the section, a row per scene, model, step and storage.
pub fn accuracy<B: Backend>(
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
    let storages = [Storage::F32, Storage::I16, Storage::F16];
    for (scene, volume, truth) in [("body", &body, &body_ref), ("ellipsoids", &ell, &ell_ref)] {
        for (model, down) in [
            (Model::Exact, 1),
            (Model::Trilinear, 1),
            (Model::Nearest, 1),
            (Model::Trilinear, 2),
        ] {
            let steps: &[f32] = match (model, down) {
                (Model::Exact, _) => &[1.0],
                (_, 1) => &[0.25, 0.5, 1.0, 2.0],
                _ => &[0.5, 1.0],
            };
            for &step in steps {
                for storage in storages {
                    let pipeline = Pipeline {
                        layout: Layout {
                            downsample: down,
                            ..Layout::default()
                        },
                        ..Pipeline::march(model, step, storage, false)
                    };
                    let g = Arc::new(pipeline.graph()?);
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
                    let step_voxels = (model != Model::Exact).then_some(step);
                    let step_txt = step_voxels.map_or("cells".to_string(), |s| format!("{s}"));
                    let model = if down > 1 {
                        format!("{model:?}/{down}")
                    } else {
                        format!("{model:?}")
                    };
                    let storage = format!("{storage:?}");
                    out(&format!(
                        "{scene:<11} {model:<12} {step_txt:>6} {storage:<8} {fps:>9.1} {max_abs:>11.3e} {rms_rel:>10.2e} {psnr:>8.1}"
                    ));
                    report.accuracy.push(AccuracyRow {
                        scene: scene.into(),
                        model,
                        step_voxels,
                        storage,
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
