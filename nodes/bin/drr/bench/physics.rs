//! Section 5, physics: what each physics stage costs against the plain monochromatic DRR, on
//! the body phantom, the gantry sweep, all devices together: noise alone, scatter alone, the
//! polychromatic model (3 materials x 64 bins: one march of three materials and the per-pixel
//! bin loop), the same with one march per material (what a graph with post-filters gets), and
//! all of it. Times are medians over the sweep; the ratio is against the plain row.

use std::sync::Arc;

use drr::engine::{Backend, DeviceInfo, Executor};
use drr::physics::{NoiseOptions, PhysicsOptions, ScatterOptions, ScatterWidth, SpectralOptions};
use drr::render::{DrrError, Renderer, Setup};
use drr::vocab::{Policy, ScatterFrom, View};

use super::options::BenchOptions;
use super::pipeline::Pipeline;
use super::print::size_name;
use super::report::{BenchReport, PhysicsRow, Stats, label};
use super::throughput::{build_phantom, host_memory_short, sweep};

/// The stage marched once per material (`apply_physics_per_material`).
const PER_MATERIAL: &str = "poly per material";

/// The stages compared, by name.
fn stages() -> Vec<(&'static str, PhysicsOptions)> {
    let noise = NoiseOptions {
        photons_per_pixel: 1e5,
        electronic_sigma: 5.0,
        seed: 1,
    };
    let scatter = ScatterOptions {
        spr: 0.5,
        width: ScatterWidth::Pixels(30.0),
        source: ScatterFrom::SingleScatter,
    };
    let spectral = SpectralOptions::deepdrr("120kVp", 64);
    vec![
        ("plain", PhysicsOptions::default()),
        (
            "noise",
            PhysicsOptions {
                noise: Some(noise),
                ..PhysicsOptions::default()
            },
        ),
        (
            "scatter",
            PhysicsOptions {
                scatter: Some(scatter),
                ..PhysicsOptions::default()
            },
        ),
        (
            "polychromatic 3x64",
            PhysicsOptions {
                spectral: Some(spectral.clone()),
                ..PhysicsOptions::default()
            },
        ),
        (
            PER_MATERIAL,
            PhysicsOptions {
                spectral: Some(spectral.clone()),
                ..PhysicsOptions::default()
            },
        ),
        (
            "poly+scatter+noise",
            PhysicsOptions {
                spectral: Some(spectral),
                scatter: Some(scatter),
                noise: Some(noise),
            },
        ),
    ]
}

pub fn physics<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    report: &mut BenchReport,
    out: &mut dyn FnMut(&str),
) -> Result<(), DrrError> {
    let views = sweep(opts.detector, opts.angles.clamp(1, 12));
    out(&format!(
        "\nPhysics: each stage against the plain DRR, {}x{} detector, {} views, devices {}",
        opts.detector[0],
        opts.detector[1],
        views.len(),
        label(devices)
    ));
    out(&format!(
        "{:<16} {:<20} {:>10} {:>10} {:>8}",
        "size", "stage", "median ms", "min ms", "x plain"
    ));
    for &size in &opts.sizes {
        let name = size_name(size);
        if let Some(reason) = host_memory_short(size) {
            out(&format!("{name:<16} skipped: {reason}"));
            continue;
        }
        let (volume, _) = build_phantom(size, &views[0], opts, out);
        let plain = Pipeline::throughput(Policy::Auto, opts).graph()?;
        let mut base_ms = None;
        for (stage, physics) in stages() {
            let graph = if physics.is_empty() {
                Pipeline::throughput(Policy::Auto, opts).graph()?
            } else if stage == PER_MATERIAL {
                drr::physics::apply_physics_per_material(&plain, &physics)?
            } else {
                drr::physics::apply_physics(&plain, &physics)?
            };
            let setup = Setup {
                max_detector: opts.detector,
                devices: Some(devices),
                ..Setup::default()
            };
            let run = || -> Result<Vec<f64>, DrrError> {
                let mut r = Renderer::with(exec, Arc::new(graph), volume.clone(), setup)?;
                r.render_view_frame(&View::new(views[0]))?;
                let mut ms = Vec::new();
                for p in &views {
                    let (_, f) = r.render_view_frame(&View::new(*p))?;
                    ms.push(f.wall_ns as f64 / 1e6);
                }
                Ok(ms)
            };
            match run() {
                Ok(ms) => {
                    let s = Stats::of(&ms);
                    let base = *base_ms.get_or_insert(s.median);
                    let ratio = s.median / base;
                    out(&format!(
                        "{name:<16} {stage:<20} {:>10.2} {:>10.2} {:>8.2}",
                        s.median, s.min, ratio
                    ));
                    report.physics.push(PhysicsRow {
                        size,
                        stage: stage.to_string(),
                        ms: s,
                        ratio_to_plain: ratio,
                    });
                }
                Err(e) => out(&format!("{name:<16} {stage:<20} skipped: {e}")),
            }
        }
    }
    Ok(())
}
