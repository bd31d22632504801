//! Real registrations on the thorax phantom: targets rendered with the exact (Siddon) march at
//! a true pose, the optimizer rendering with the trilinear march, so it never sees its own
//! image. Sim backend (the CPU reference kernels) and PoCL.

use std::sync::Arc;
use std::time::Instant;

use super::*;
use crate::engine::backend::sim::SimDevice;
use crate::geometry::{ConeBeam, Pose, Projection};
use crate::{Image, ImageKind, Renderer, Volume};

/// HU to attenuation, one brick, a plain march.
fn graph(model: &str, step_voxels: f32, downsample: u32) -> Arc<crate::DrrGraph> {
    graph_with(model, step_voxels, downsample, "")
}

/// As [`graph`], with PostFilter ops (a detector blur for the targets).
fn graph_with(model: &str, step_voxels: f32, downsample: u32, post: &str) -> Arc<crate::DrrGraph> {
    let down = if downsample > 1 {
        format!(", Downsample(factor: {downsample})")
    } else {
        String::new()
    };
    let text = format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(bricks_per_device: 1),
            "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194){down}]),
            "march": RayMarch(model: {model}, step_voxels: {step_voxels}),
            "post": PostFilter(ops: [{post}]),
            "sum": Composite(),
        }}, edges: [("split", "mu"), ("mu", "march"), ("march", "post"), ("post", "sum")])"#
    );
    Arc::new(crate::parse_graph(&format!("{model}-{downsample}"), &text).unwrap())
}

fn phantom() -> Arc<Volume> {
    Arc::new(crate::phantom::thorax([64, 64, 48]))
}

/// AP (source anterior, gantry 90) or lateral (source on the left, gantry 0), 64 x 64 pixels
/// over 450 mm at the detector (300 mm at the isocentre, 4.7 mm a pixel there).
fn view(gantry_deg: f64) -> Projection {
    ConeBeam {
        dim: [64, 64],
        detector_size_mm: [450.0, 450.0],
        gantry_angle_deg: gantry_deg,
        ..ConeBeam::default()
    }
    .projection()
}

const AP: f64 = 90.0;
const LATERAL: f64 = 0.0;

fn sim() -> crate::engine::Executor<crate::engine::backend::sim::SimBackend> {
    crate::open_simulated(vec![SimDevice::cpu("sim0")])
}

fn truth() -> Pose {
    Pose {
        rotation_deg: [2.0, -1.5, 3.0],
        translation_mm: [4.0, -12.0, 5.0],
        centre_mm: None,
    }
}

/// Photons per detector pixel in the open beam: quantum noise of a low-dose radiograph at
/// these large pixels.
const PHOTONS: f64 = 2e4;

/// Targets as an X-ray would be: rendered with the exact march at `pose`, blurred by the
/// detector (a Gaussian of 0.7 px), with Poisson quantum noise (`PHOTONS` in the open beam,
/// drr::physics's sampler), and taken back to the log domain.
fn targets<B: crate::engine::Backend>(
    exec: &crate::engine::Executor<B>,
    volume: &Arc<Volume>,
    gantries: &[f64],
    pose: &Pose,
) -> Vec<Target> {
    let g = graph_with("Exact", 1.0, 1, "Gaussian2D(sigma_px: 0.7)");
    let mut exact = Renderer::new(exec, g, volume.clone(), [64, 64]).unwrap();
    gantries
        .iter()
        .enumerate()
        .map(|(k, &g)| {
            let p = view(g);
            let mut image = exact.render_posed(&p, pose).unwrap();
            let mut intensity: Vec<f32> = image.data.iter().map(|v| (-v).exp()).collect();
            let noise = crate::physics::noise::Noise {
                photons_per_pixel: PHOTONS,
                electronic_sigma_photons: 0.0,
                seed: 5 + k as u64,
            };
            noise.apply(&mut intensity, p.cols).unwrap();
            // A pixel that counted nothing reads as one photon (the log stays finite).
            let floor = (1.0 / PHOTONS) as f32;
            for (v, i) in image.data.iter_mut().zip(&intensity) {
                *v = -i.max(floor).ln();
            }
            Target::new(image, p)
        })
        .collect()
}

fn errors(found: &Pose, truth: &Pose) -> ([f64; 3], [f64; 3]) {
    (
        std::array::from_fn(|k| found.rotation_deg[k] - truth.rotation_deg[k]),
        std::array::from_fn(|k| found.translation_mm[k] - truth.translation_mm[k]),
    )
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// What a run found, printed for the record (`--nocapture`).
struct Found {
    rot_err: [f64; 3],
    trans_err: [f64; 3],
    mtre_3d: f64,
    mtre_projected: f64,
}

fn assess(label: &str, res: &RegistrationResult, volume: &Volume, seconds: f64) -> Found {
    let points = mtre::body_points(volume, 1000, -300.0, 7);
    let c = volume.centre_mm();
    let (rot_err, trans_err) = errors(&res.pose, &truth());
    let found = Found {
        rot_err,
        trans_err,
        mtre_3d: mtre::mtre_3d(&points, &truth(), &res.pose, c),
        mtre_projected: mtre::mtre_projected(&points, &truth(), &res.pose, c, &view(AP)).unwrap(),
    };
    eprintln!(
        "{label}: rotation error {rot_err:.3?} deg, translation error {trans_err:.3?} mm, \
         mTRE 3D {:.3} mm, projected (AP) {:.3} mm; {} evaluations {:?}, {} renders, {seconds:.2} s; \
         metric {:.4} (from {:.4}); stops {:?}",
        found.mtre_3d,
        found.mtre_projected,
        res.evaluations,
        res.stages.iter().map(|s| s.evaluations).collect::<Vec<_>>(),
        res.renders,
        res.metric,
        res.initial_metric,
        res.stages.iter().map(|s| s.stop).collect::<Vec<_>>(),
    );
    found
}

/// The body's scale for the parameters (RMS radius of its points about the centre).
fn body_scale(volume: &Volume) -> ParamScale {
    ParamScale::for_points(
        &mtre::body_points(volume, 1000, -300.0, 7),
        volume.centre_mm(),
    )
}

/// The default schedule on a budget a test can afford, its global stage on renderer 1 (the
/// volume pyramid's coarse level) at half the detector.
fn schedule() -> Vec<Stage> {
    let mut s = Stage::default_schedule();
    if let Optimizer::Cmaes(o) = &mut s[0].optimizer {
        o.max_evaluations = 360;
        o.tol_x = 0.1;
    }
    s[0].level = 1;
    s
}

#[test]
fn one_view_finds_the_in_plane_pose_and_two_views_also_the_depth() {
    let exec = sim();
    let volume = phantom();
    let mut fine =
        Renderer::new(&exec, graph("Trilinear", 1.0, 1), volume.clone(), [64, 64]).unwrap();
    let mut coarse =
        Renderer::new(&exec, graph("Trilinear", 1.0, 2), volume.clone(), [64, 64]).unwrap();
    let run = |targets: Vec<Target>, renderers: &mut [&mut dyn PoseRenderer]| {
        let reg = Registration::new(targets, Metric::MNCC)
            .unwrap()
            .scale(body_scale(&volume))
            .stages(schedule());
        let t = Instant::now();
        let res = reg.run(renderers).unwrap();
        (res, t.elapsed().as_secs_f64())
    };
    // AP: its rays run along y (the depth); x and z lie in the detector plane.
    let (one, secs) = run(
        targets(&exec, &volume, &[AP], &truth()),
        &mut [&mut fine, &mut coarse],
    );
    let single = assess("one view (AP), mNCC, sim", &one, &volume, secs);
    assert!(one.converged, "{}", one.stop);
    assert!(max_abs(&single.rot_err) < 0.5, "{:?}", single.rot_err);
    assert!(single.trans_err[0].abs() < 1.0 && single.trans_err[2].abs() < 1.0);
    // The issue's success criterion for one view.
    assert!(single.mtre_projected < 1.0, "{}", single.mtre_projected);

    let (two, secs) = run(
        targets(&exec, &volume, &[AP, LATERAL], &truth()),
        &mut [&mut fine, &mut coarse],
    );
    let both = assess("two views (AP + lateral), mNCC, sim", &two, &volume, secs);
    assert!(two.converged, "{}", two.stop);
    assert!(max_abs(&both.rot_err) < 0.5, "{:?}", both.rot_err);
    assert!(max_abs(&both.trans_err) < 1.0, "{:?}", both.trans_err);
    // ... and for two.
    assert!(both.mtre_3d < 1.0, "{}", both.mtre_3d);
    // Depth: a single view sees it only through the magnification (1% per 10 mm here), which
    // the noise drowns; the lateral view sees it directly.
    let (depth_one, depth_two) = (single.trans_err[1].abs(), both.trans_err[1].abs());
    assert!(
        depth_one > 1.5 && depth_one > 3.0 * depth_two,
        "{depth_one} vs {depth_two}"
    );
    // The counts add up (the first stage's include the overlap check at the initial pose),
    // and each stage's best only improves.
    assert_eq!(
        two.evaluations,
        two.stages.iter().map(|s| s.evaluations).sum::<usize>()
    );
    assert_eq!(two.renders, 2 * two.evaluations);
    for s in &two.stages {
        assert!(
            s.history.windows(2).all(|w| w[1] >= w[0]),
            "{:?}",
            s.history
        );
    }
    assert!(two.metric > two.initial_metric);
}

#[test]
fn every_metric_registers_two_views_from_a_small_offset() {
    let exec = sim();
    let volume = phantom();
    let mut r = Renderer::new(&exec, graph("Trilinear", 1.0, 1), volume.clone(), [64, 64]).unwrap();
    let t = targets(&exec, &volume, &[AP, LATERAL], &truth());
    // Start 1 degree and 2-3 mm off; Nelder-Mead alone on the half-size detector.
    let start = Pose {
        rotation_deg: [1.0, -2.5, 2.0],
        translation_mm: [6.0, -10.0, 2.5],
        centre_mm: None,
    };
    let local = Stage::new(Optimizer::NelderMead(NelderMeadOptions {
        step: 1.0,
        max_evaluations: 400,
        tol_x: 0.02,
        tol_f: 1e-6,
    }))
    .detector_factor(2);
    for metric in [Metric::Ncc, Metric::GradNcc, Metric::MI] {
        let reg = Registration::new(t.clone(), metric)
            .unwrap()
            .scale(body_scale(&volume))
            .initial_pose(start)
            .stages(vec![local]);
        let clock = Instant::now();
        let res = reg.run(&mut [&mut r]).unwrap();
        let f = assess(
            &format!("two views, {}, Nelder-Mead at 32x32, sim", metric.name()),
            &res,
            &volume,
            clock.elapsed().as_secs_f64(),
        );
        assert!(res.converged, "{}: {}", metric.name(), res.stop);
        assert!(f.mtre_3d < 1.0, "{}: mTRE {}", metric.name(), f.mtre_3d);
    }
}

/// A renderer that needs no engine: four Gaussian spots (sigma 1.5 px) where four points of a
/// "volume" centred on the origin project, for testing the loop itself.
fn spots(v: &PoseView) -> Image {
    let points = [
        [0.0, 0.0, 0.0],
        [40.0, 10.0, -30.0],
        [-30.0, -20.0, 50.0],
        [10.0, 60.0, 20.0],
    ];
    let w = v.pose.world_from_volume([0.0; 3]);
    let p = &v.projection;
    let at: Vec<(f64, f64)> = points
        .iter()
        .filter_map(|x| p.project(w.apply(*x)))
        .collect();
    let data = (0..p.rows * p.cols)
        .map(|i| {
            let (r, c) = ((i / p.cols) as f64, (i % p.cols) as f64);
            at.iter()
                .map(|(sr, sc)| (-((r - sr).powi(2) + (c - sc).powi(2)) / 4.5).exp())
                .sum::<f64>() as f32
        })
        .collect();
    Image {
        rows: p.rows,
        cols: p.cols,
        kind: ImageKind::Other,
        window: None,
        data,
    }
}

fn small_view(gantry_deg: f64) -> Projection {
    ConeBeam {
        dim: [32, 32],
        detector_size_mm: [300.0, 300.0],
        gantry_angle_deg: gantry_deg,
        ..ConeBeam::default()
    }
    .projection()
}

fn spot_target(gantry_deg: f64, pose: &Pose) -> Target {
    let projection = small_view(gantry_deg);
    Target::new(
        spots(&PoseView {
            projection,
            pose: *pose,
        }),
        projection,
    )
}

#[test]
fn populations_are_batches_and_a_spent_budget_is_not_convergence() {
    let truth = Pose {
        rotation_deg: [0.0, 1.0, 0.0],
        translation_mm: [2.0, 0.0, -3.0],
        centre_mm: None,
    };
    let targets = vec![spot_target(AP, &truth), spot_target(LATERAL, &truth)];
    let batches = std::cell::RefCell::new(Vec::new());
    let mut renderer = |views: &[PoseView]| -> Result<Vec<Image>, crate::DrrError> {
        batches.borrow_mut().push(views.len());
        Ok(views.iter().map(spots).collect())
    };
    let cmaes = |max_evaluations| {
        Stage::new(Optimizer::Cmaes(CmaesOptions {
            population: 12,
            sigma: 1.0,
            max_evaluations,
            tol_x: 1e-3,
            tol_f: 1e-10,
            seed: 3,
        }))
    };
    // A budget of three generations: it stops there and says so.
    let reg = Registration::new(targets.clone(), Metric::Ncc)
        .unwrap()
        .stages(vec![cmaes(36)]);
    let mut seen = Vec::new();
    let res = reg
        .run_observed(&mut [&mut renderer], &mut |p| seen.push(p.evaluations))
        .unwrap();
    assert!(!res.converged);
    assert_eq!(res.stop, Stop::MaxEvaluations);
    assert_eq!(
        res.stop.to_string(),
        "not converged: the evaluation budget ran out"
    );
    // The initial pose, then one batch per generation: 12 poses x 2 views.
    assert_eq!(*batches.borrow(), vec![2, 24, 24, 24]);
    assert_eq!((res.evaluations, res.renders), (37, 74));
    assert_eq!(seen, vec![13, 25, 37]);
    assert_eq!(res.stages[0].iterations, 3);
    assert_eq!(res.history.len(), 3);
    let json = res.to_json();
    assert_eq!(json["converged"], false);
    assert_eq!(json["evaluations"], 37);
    assert_eq!(json["pose"].as_array().unwrap().len(), 6);
    assert_eq!(
        json["stages"][0]["stop"],
        "not converged: the evaluation budget ran out"
    );

    // Given the budget, CMA-ES then Nelder-Mead converge onto the truth.
    batches.borrow_mut().clear();
    let local = Stage::new(Optimizer::NelderMead(NelderMeadOptions {
        step: 0.3,
        max_evaluations: 600,
        tol_x: 1e-4,
        tol_f: 1e-10,
    }));
    let reg = reg.stages(vec![cmaes(2400), local]);
    let res = reg.run(&mut [&mut renderer]).unwrap();
    assert!(res.converged, "{}", res.stop);
    assert!(res.stages.iter().all(|s| s.converged), "{:?}", res.stages);
    let (er, et) = errors(&res.pose, &truth);
    assert!(max_abs(&er) < 0.01 && max_abs(&et) < 0.01, "{er:?} {et:?}");
    assert!(res.metric > 0.999_999, "{}", res.metric);
    // Nelder-Mead's first batch, after CMA-ES's poses, is its simplex: 7 poses x 2 views.
    let b = batches.borrow();
    let poses_before: Vec<usize> = b
        .iter()
        .scan(0, |sum, n| {
            let before = *sum;
            *sum += n / 2;
            Some(before)
        })
        .collect();
    let k = poses_before
        .iter()
        .position(|&p| p == res.stages[0].evaluations);
    assert_eq!(b[k.expect("a batch starts the local stage")], 14);
}

#[test]
fn bad_input_is_refused_naming_the_field() {
    let ok = spot_target(AP, &Pose::default());
    let mut renderer = |views: &[PoseView]| -> Result<Vec<Image>, crate::DrrError> {
        Ok(views.iter().map(spots).collect())
    };
    let err = |r: Result<RegistrationResult, RegisterError>| r.unwrap_err().to_string();

    assert!(matches!(
        Registration::new(vec![], Metric::Ncc),
        Err(RegisterError::NoTargets)
    ));
    let mut wrong = ok.clone();
    wrong.projection = small_view(AP);
    wrong.projection.cols = 30;
    let e = Registration::new(vec![ok.clone(), wrong], Metric::Ncc).unwrap_err();
    assert_eq!(
        e.to_string(),
        "targets[1].image is 32x32 pixels but its projection's detector is 32x30"
    );
    let mut nan = ok.clone();
    nan.image.data[40] = f32::NAN;
    let e = Registration::new(vec![nan], Metric::MI).unwrap_err();
    assert_eq!(
        e.to_string(),
        "targets[0].image: target pixel (1, 8) is NaN (not finite)"
    );
    let mut flat = ok.clone();
    flat.image.data.fill(0.25);
    let e = Registration::new(vec![flat], Metric::Ncc).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("targets[0].image: target is constant (0.25)"),
        "{e}"
    );
    let e =
        Registration::new(vec![ok.clone().with_mask(vec![0.0; 1024])], Metric::Ncc).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("targets[0].mask: the mask keeps 0 pixels"),
        "{e}"
    );

    let reg = Registration::new(vec![ok.clone()], Metric::Ncc).unwrap();
    // The volume 2 m away along z: nothing in view.
    let away = Pose {
        translation_mm: [0.0, 0.0, 2000.0],
        ..Pose::default()
    };
    let e = err(reg.clone().initial_pose(away).run(&mut [&mut renderer]));
    assert!(
        e.starts_with("initial_pose: the DRR of targets[0] is empty"),
        "{e}"
    );
    // Only the second view misses the volume.
    let mut elsewhere = ConeBeam {
        dim: [32, 32],
        detector_size_mm: [300.0, 300.0],
        isocenter_mm: [0.0, 0.0, 900.0],
        ..ConeBeam::default()
    }
    .projection();
    elsewhere.rows = 32;
    let mut second = ok.clone();
    second.projection = elsewhere;
    let two = Registration::new(vec![ok.clone(), second], Metric::Ncc).unwrap();
    assert!(matches!(
        two.run(&mut [&mut renderer]),
        Err(RegisterError::NoOverlap { index: 1 })
    ));
    let nan_pose = Pose {
        rotation_deg: [f64::NAN, 0.0, 0.0],
        ..Pose::default()
    };
    let e = err(reg.clone().initial_pose(nan_pose).run(&mut [&mut renderer]));
    assert!(
        e.starts_with("initial_pose.rotation_deg: [NaN, 0.0, 0.0] is not finite"),
        "{e}"
    );
    let mut stages = Stage::default_schedule();
    stages[1].level = 1;
    let e = err(reg.clone().stages(stages).run(&mut [&mut renderer]));
    assert_eq!(e, "stages[1].level: 1, but 1 renderer(s) were given");
    let e = err(reg.clone().stages(vec![]).run(&mut [&mut renderer]));
    assert_eq!(e, "stages: none given");
    let coarse = Stage::default_schedule()[1].detector_factor(16);
    let e = err(reg.clone().stages(vec![coarse]).run(&mut [&mut renderer]));
    assert!(
        e.starts_with("stages[0].detector_factor: 16 leaves targets[0] unusable"),
        "{e}"
    );
    let e = err(reg
        .clone()
        .stages(vec![coarse.detector_factor(0)])
        .run(&mut [&mut renderer]));
    assert_eq!(e, "stages[0].detector_factor: must be at least 1");
    let e = err(reg
        .clone()
        .scale(ParamScale {
            deg_per_unit: 1.0,
            mm_per_unit: 0.0,
        })
        .run(&mut [&mut renderer]));
    assert_eq!(e, "scale.mm_per_unit: 0 must be positive and finite");

    // A renderer that fails, or hands back the wrong images, stops the run with its error.
    let mut failing = |_: &[PoseView]| -> Result<Vec<Image>, crate::DrrError> {
        Err(crate::DrrError::other("device lost"))
    };
    let e = err(reg.run(&mut [&mut failing]));
    assert_eq!(e, "rendering failed: device lost");
    let mut short = |_: &[PoseView]| -> Result<Vec<Image>, crate::DrrError> { Ok(vec![]) };
    let e = err(reg.run(&mut [&mut short]));
    assert_eq!(e, "renderer for stages[0]: 0 images for 1 views");
}

#[test]
fn no_overlap_with_the_real_renderer() {
    let exec = sim();
    let volume = phantom();
    let mut r = Renderer::new(&exec, graph("Trilinear", 1.0, 1), volume.clone(), [64, 64]).unwrap();
    let t = targets(&exec, &volume, &[AP], &truth());
    let reg = Registration::new(t, Metric::Ncc)
        .unwrap()
        .initial_pose(Pose {
            translation_mm: [0.0, 0.0, 1500.0],
            ..Pose::default()
        });
    assert!(matches!(
        reg.run(&mut [&mut r]),
        Err(RegisterError::NoOverlap { index: 0 })
    ));
}

/// The OpenCL devices (PoCL here); a missing platform fails the test unless DRR_SKIP_OPENCL=1
/// (as the integration tests do).
fn opencl() -> Option<crate::engine::Executor<crate::engine::backend::opencl::OpenClBackend>> {
    match crate::open_opencl(&|_| true) {
        Ok(e) => Some(e),
        Err(e) if std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1") => {
            eprintln!("skipped (DRR_SKIP_OPENCL=1): {e}");
            None
        }
        Err(e) => {
            panic!("no OpenCL device ({e}); install pocl-opencl-icd, or set DRR_SKIP_OPENCL=1")
        }
    }
}

#[test]
fn registers_two_views_on_opencl() {
    let Some(exec) = opencl() else { return };
    let volume = phantom();
    let mut fine =
        Renderer::new(&exec, graph("Trilinear", 1.0, 1), volume.clone(), [64, 64]).unwrap();
    let mut coarse =
        Renderer::new(&exec, graph("Trilinear", 1.0, 2), volume.clone(), [64, 64]).unwrap();
    let t = targets(&exec, &volume, &[AP, LATERAL], &truth());
    let reg = Registration::new(t, Metric::GradNcc)
        .unwrap()
        .scale(body_scale(&volume))
        .stages(schedule());
    let clock = Instant::now();
    let res = reg.run(&mut [&mut fine, &mut coarse]).unwrap();
    let seconds = clock.elapsed().as_secs_f64();
    assert_recovered("two views, gradncc, OpenCL", &res, &volume, seconds);
}

/// A two-view run converged to the true pose: within 0.5 degree and 1 mm, 3D mTRE < 1 mm.
fn assert_recovered(label: &str, res: &RegistrationResult, volume: &Volume, seconds: f64) {
    let f = assess(label, res, volume, seconds);
    assert!(res.converged, "{}", res.stop);
    assert!(
        max_abs(&f.rot_err) < 0.5 && max_abs(&f.trans_err) < 1.0,
        "{:?} {:?}",
        f.rot_err,
        f.trans_err
    );
    assert!(f.mtre_3d < 1.0, "{}", f.mtre_3d);
}

/// Two views registered through device scorers whose frames hold a whole CMA-ES population
/// times both views (the batched march and `Similarity` scoring each view): the coarse level
/// a volume pyramid's (`pyramid::downsampled`), the fine one the full volume.
fn registers_in_batch_frames<B: crate::engine::Backend>(
    exec: &crate::engine::Executor<B>,
    label: &str,
) {
    let volume = phantom();
    let t = targets(exec, &volume, &[AP, LATERAL], &truth());
    let reg = Registration::new(t, Metric::MNCC)
        .unwrap()
        .scale(body_scale(&volume))
        .stages(schedule());
    let plain = || Arc::into_inner(graph("Trilinear", 1.0, 1)).unwrap();
    let mut fine = DeviceScorer::new(exec, plain(), volume.clone(), &reg).unwrap();
    let coarse_graph = super::pyramid::downsampled(plain(), 2).unwrap();
    let mut coarse = DeviceScorer::new(exec, coarse_graph, volume.clone(), &reg).unwrap();
    // The default schedule's population of 12, in both views.
    assert_eq!(fine.renderer().max_batch(), 24);
    let clock = Instant::now();
    let res = reg.run_on_device(&mut [&mut fine, &mut coarse]).unwrap();
    assert_recovered(label, &res, &volume, clock.elapsed().as_secs_f64());
    assert_eq!(res.renders, 2 * res.evaluations);
}

#[test]
fn registers_two_views_in_batch_frames_on_the_simulated_backend() {
    registers_in_batch_frames(&sim(), "two views, mNCC, batch frames, sim");
}

#[test]
fn registers_two_views_in_batch_frames_on_opencl() {
    let Some(exec) = opencl() else { return };
    registers_in_batch_frames(&exec, "two views, mNCC, batch frames, OpenCL");
}
