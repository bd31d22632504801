//! Section 5, registration (`--only register`; not in the default run, it takes minutes):
//! trials of `drr::register` from random starts, scored on the device (the `Similarity` node).
//! Each trial draws a true pose, renders its targets with a different ray model than the
//! optimizer's (exact against trilinear), blurs them as a detector does and adds Poisson noise,
//! so the optimizer never sees its own image; then registers from the true pose plus an offset
//! uniform within +-deg per rotation and +-mm per translation. Success is the issue's: projected
//! mTRE < 1 mm for one view (DiffPose's), 3D mTRE < 1 mm for two.
//!
//! Cases (`--register-cases`): `phantom`, the thorax phantom (128x128x96 at a 128² detector;
//! `--quick`: 64x64x48 at 64²), and `ct`, the CT-like volume of `--ct-size` (512x512x133 at
//! 256², the issue's GPU case; `--quick`: 128x128x34 at 64²). Each case also measures what a
//! candidate costs when a CMA-ES population (x views) is one batch frame against one frame a
//! candidate.

use std::sync::Arc;

use drr::engine::{Backend, DeviceInfo, Executor};
use drr::geometry::{ConeBeam, Pose, Projection};
use drr::register::{
    DeviceScorer, Metric, ParamScale, PoseScorer, PoseView, Registration, Target, mtre,
};
use drr::render::{DrrError, Renderer, Setup};
use drr::{Volume, phantom};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use super::options::{BenchOptions, RegisterCase};
use super::report::Stats;

/// Photons per detector pixel in the open beam (a low-dose radiograph at these pixels).
const PHOTONS: f64 = 1e4;
/// The detector's blur, Gaussian sigma in pixels.
const BLUR_PX: f64 = 0.7;
/// True poses: within +-this many degrees and mm of the identity.
const TRUTH_DEG: f64 = 5.0;
const TRUTH_MM: f64 = 10.0;
/// Gantry angles: AP (source anterior) and lateral.
const AP: f64 = 90.0;
const LATERAL: f64 = 0.0;

#[derive(Clone, Debug, Serialize)]
pub struct RegisterRow {
    pub volume: String,
    pub detector: [usize; 2],
    pub views: usize,
    pub metric: String,
    pub offset_deg: f64,
    pub offset_mm: f64,
    pub trials: usize,
    pub successes: usize,
    pub converged: usize,
    /// Projected mTRE through the AP view, and 3D mTRE, mm.
    pub mtre_projected_mm: Stats,
    pub mtre_3d_mm: Stats,
    /// Wall time of a registration (setup excluded: `setup_s`).
    pub seconds: Stats,
    pub seconds_p95: f64,
    pub setup_s: Stats,
    pub evaluations: Stats,
    pub ms_per_evaluation: f64,
    /// Views a frame held (a CMA-ES population times the views).
    pub batch_views: usize,
    /// One population's render and score per candidate (all its views): as one batch frame,
    /// and one frame a view (median of a few repeats), ms.
    pub candidate_ms_batched: f64,
    pub candidate_ms_one_a_frame: f64,
}

fn graph(model: &str, post: &str) -> Result<drr::DrrGraph, DrrError> {
    let text = format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(bricks_per_device: 1),
            "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194)]),
            "march": RayMarch(model: {model}, step_voxels: 1.0),
            "post": PostFilter(ops: [{post}]),
            "sum": Composite(),
        }}, edges: [("split", "mu"), ("mu", "march"), ("march", "post"), ("post", "sum")])"#
    );
    drr::parse_graph(&format!("bench-register-{model}"), &text)
}

fn view(gantry_deg: f64, detector: [usize; 2]) -> Projection {
    ConeBeam {
        dim: detector,
        detector_size_mm: [450.0, 450.0],
        gantry_angle_deg: gantry_deg,
        ..ConeBeam::default()
    }
    .projection()
}

fn uniform_pose(rng: &mut impl Rng, deg: f64, mm: f64, around: &Pose) -> Pose {
    let mut p = *around;
    for k in 0..3 {
        p.rotation_deg[k] += rng.random_range(-deg..=deg);
        p.translation_mm[k] += rng.random_range(-mm..=mm);
    }
    p
}

/// The targets of `truth`: exact march, detector blur, Poisson noise, back to the log domain.
fn targets<B: Backend>(
    exact: &mut Renderer<B>,
    views: &[Projection],
    truth: &Pose,
    seed: u64,
) -> Result<Vec<Target>, DrrError> {
    let mut out = Vec::with_capacity(views.len());
    for (k, p) in views.iter().enumerate() {
        let mut image = exact.render_posed(p, truth)?;
        let mut intensity: Vec<f32> = image.data.iter().map(|v| (-v).exp()).collect();
        let noise = drr::physics::noise::Noise {
            photons_per_pixel: PHOTONS,
            electronic_sigma_photons: 0.0,
            seed: seed * 16 + k as u64,
        };
        noise
            .apply(&mut intensity, p.cols)
            .map_err(DrrError::from)?;
        let floor = (1.0 / PHOTONS) as f32;
        for (v, i) in image.data.iter_mut().zip(&intensity) {
            *v = -i.max(floor).ln();
        }
        out.push(Target::new(image, *p));
    }
    Ok(out)
}

/// Runs the section: per volume, one view and two, each offset range, `trials` registrations.
pub fn register<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    trials: usize,
    out: &mut dyn FnMut(&str),
) -> Result<Vec<RegisterRow>, DrrError> {
    let mut volumes: Vec<(String, Volume, [usize; 2])> = Vec::new();
    for case in &opts.register_cases {
        match case {
            RegisterCase::Phantom => {
                let (dims, detector) = if opts.quick {
                    ([64, 64, 48], [64, 64])
                } else {
                    ([128, 128, 96], [128, 128])
                };
                volumes.push((format!("thorax {dims:?}"), phantom::thorax(dims), detector));
            }
            RegisterCase::Ct => {
                let detector = if opts.quick { [64, 64] } else { [256, 256] };
                let d = opts.ct_size;
                volumes.push((
                    format!("CT-like {}x{}x{}", d[0], d[1], d[2]),
                    phantom::ct_like(d),
                    detector,
                ));
            }
        }
    }
    let ranges: &[(f64, f64)] = if opts.quick {
        &[(10.0, 20.0)]
    } else {
        &[(10.0, 20.0), (20.0, 40.0)]
    };
    let metric = Metric::MNCC;
    out("");
    out(&format!(
        "registration: {trials} trials a case, {} on the device, default schedule \
         (CMA-ES at half the detector, then Nelder-Mead); targets: exact march, blur {BLUR_PX} px, \
         {PHOTONS:.0} photons/pixel; success: projected mTRE < 1 mm (1 view), 3D < 1 mm (2 views)",
        metric.name()
    ));
    out(&format!(
        "  {:<30} {:>5} {:>9} {:>8} {:>10} {:>10} {:>8} {:>8} {:>7} {:>7} {:>15}",
        "volume, detector",
        "views",
        "offset",
        "success",
        "mTRE2D mm",
        "mTRE3D mm",
        "median s",
        "p95 s",
        "evals",
        "ms/eval",
        "ms/cand b/1"
    ));
    let mut rows = Vec::new();
    for (name, volume, detector) in volumes {
        let setup = |max_batch: usize| Setup {
            max_detector: detector,
            devices: Some(devices),
            max_batch,
            ..Setup::default()
        };
        let volume = Arc::new(volume);
        let points = mtre::body_points(&volume, 1000, -300.0, 7);
        let scale = ParamScale::for_points(&points, volume.centre_mm());
        let blur = format!("Gaussian2D(sigma_px: {BLUR_PX})");
        let mut exact = Renderer::with(
            exec,
            Arc::new(graph("Exact", &blur)?),
            volume.clone(),
            setup(1),
        )?;
        for n_views in [1, 2] {
            let views: Vec<Projection> = [AP, LATERAL][..n_views]
                .iter()
                .map(|&g| view(g, detector))
                .collect();
            let mut cost = None;
            for &(deg, mm) in ranges {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + n_views as u64);
                let (mut m2, mut m3, mut secs, mut setups, mut evals) =
                    (vec![], vec![], vec![], vec![], vec![]);
                let (mut successes, mut converged) = (0, 0);
                for trial in 0..trials {
                    let truth = uniform_pose(&mut rng, TRUTH_DEG, TRUTH_MM, &Pose::default());
                    let start = uniform_pose(&mut rng, deg, mm, &truth);
                    let t = targets(&mut exact, &views, &truth, trial as u64)?;
                    let reg = Registration::new(t, metric)
                        .map_err(DrrError::from)?
                        .scale(scale)
                        .initial_pose(start);
                    let clock = std::time::Instant::now();
                    let mut scorer = DeviceScorer::with(
                        exec,
                        graph("Trilinear", "")?,
                        volume.clone(),
                        &reg,
                        setup(reg.batch_views()),
                    )
                    .map_err(DrrError::from)?;
                    setups.push(clock.elapsed().as_secs_f64());
                    if cost.is_none() {
                        let mut single = DeviceScorer::with(
                            exec,
                            graph("Trilinear", "")?,
                            volume.clone(),
                            &reg,
                            setup(1),
                        )
                        .map_err(DrrError::from)?;
                        cost = Some(candidate_cost(&reg, &start, &mut scorer, &mut single)?);
                    }
                    let res = match reg.run_on_device(&mut [&mut scorer]) {
                        Ok(r) => r,
                        // A start that left the view counts as a failure.
                        Err(drr::register::RegisterError::NoOverlap { .. }) => {
                            m2.push(f64::INFINITY);
                            m3.push(f64::INFINITY);
                            continue;
                        }
                        Err(e) => return Err(e.into()),
                    };
                    let c = volume.centre_mm();
                    let projected = mtre::mtre_projected(&points, &truth, &res.pose, c, &views[0])
                        .unwrap_or(f64::INFINITY);
                    let full = mtre::mtre_3d(&points, &truth, &res.pose, c);
                    let ok = if n_views == 1 {
                        projected < 1.0
                    } else {
                        full < 1.0
                    };
                    successes += ok as usize;
                    converged += res.converged as usize;
                    m2.push(projected);
                    m3.push(full);
                    secs.push(res.seconds);
                    evals.push(res.evaluations as f64);
                }
                let mut sorted = secs.clone();
                sorted.sort_by(f64::total_cmp);
                let p95 = sorted
                    .get(((sorted.len() as f64 * 0.95).ceil() as usize).saturating_sub(1))
                    .copied()
                    .unwrap_or(f64::NAN);
                let total_evals: f64 = evals.iter().sum();
                let (batch_views, batched_ms, single_ms) = cost.unwrap_or((0, f64::NAN, f64::NAN));
                let row = RegisterRow {
                    volume: name.clone(),
                    detector,
                    views: n_views,
                    metric: metric.name().into(),
                    offset_deg: deg,
                    offset_mm: mm,
                    trials,
                    successes,
                    converged,
                    mtre_projected_mm: Stats::of(&m2),
                    mtre_3d_mm: Stats::of(&m3),
                    seconds: Stats::of(&secs),
                    seconds_p95: p95,
                    setup_s: Stats::of(&setups),
                    evaluations: Stats::of(&evals),
                    ms_per_evaluation: 1e3 * secs.iter().sum::<f64>() / total_evals.max(1.0),
                    batch_views,
                    candidate_ms_batched: batched_ms,
                    candidate_ms_one_a_frame: single_ms,
                };
                out(&format!(
                    "  {:<30} {:>5} {:>9} {:>7.0}% {:>10.3} {:>10.3} {:>8.2} {:>8.2} {:>7.0} {:>7.2} {:>15}",
                    format!("{name}, {}x{}", detector[0], detector[1]),
                    n_views,
                    format!("{deg:.0}°/{mm:.0}mm"),
                    100.0 * successes as f64 / trials.max(1) as f64,
                    row.mtre_projected_mm.median,
                    row.mtre_3d_mm.median,
                    row.seconds.median,
                    row.seconds_p95,
                    row.evaluations.median,
                    row.ms_per_evaluation,
                    format!("{batched_ms:.3}/{single_ms:.3}"),
                ));
                rows.push(row);
            }
        }
    }
    Ok(rows)
}

/// Repeats of the population timing (the median is kept).
const COST_REPEATS: usize = 5;

/// One CMA-ES population (x every target's view) around `start`, rendered and scored as one
/// batch frame by `batched` and one view a frame by `single`: (views a frame, ms per candidate
/// batched, ms per candidate one a frame), medians of a few repeats after a warm-up.
fn candidate_cost(
    reg: &Registration,
    start: &Pose,
    batched: &mut dyn PoseScorer,
    single: &mut dyn PoseScorer,
) -> Result<(usize, f64, f64), DrrError> {
    let views = reg.targets().len();
    let candidates = reg.batch_views() / views.max(1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(77);
    let requests: Vec<PoseView> = (0..candidates)
        .flat_map(|_| {
            let pose = uniform_pose(&mut rng, 3.0, 5.0, start);
            reg.targets()
                .iter()
                .map(move |t| PoseView {
                    projection: t.projection,
                    pose,
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let time = |scorer: &mut dyn PoseScorer| -> Result<f64, DrrError> {
        scorer.score_batch(&requests)?;
        let mut t = Vec::with_capacity(COST_REPEATS);
        for _ in 0..COST_REPEATS {
            let clock = std::time::Instant::now();
            scorer.score_batch(&requests)?;
            t.push(clock.elapsed().as_secs_f64() * 1e3 / candidates as f64);
        }
        Ok(Stats::of(&t).median)
    };
    let b = time(batched)?;
    let s = time(single)?;
    Ok((requests.len(), b, s))
}
