//! `drr register`: finds the volume's pose that makes its DRRs match one or more X-rays
//! (`drr::register`), scoring each candidate on the device that rendered it (the graph gains a
//! `Similarity` node) or, with `--score-on host`, with the f64 references. Writes the result as
//! JSON and an overlay of the final DRR's edges on each target; exits 0 when the last stage
//! converged, 3 when it did not (the result says why), 2 on bad input, 1 on a failure.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use drr::engine::backend::sim::SimDevice;
use drr::engine::{Backend, Executor};
use drr::geometry::Pose;
use drr::register::image2d::{self, Intensity};
use drr::register::{
    CmaesOptions, DeviceScorer, MaskError, Metric, NelderMeadOptions, Optimizer, ParamScale,
    PoseRenderer, PoseScorer, Progress, RegisterError, Registration, RegistrationResult, Stage,
    Target, assign_levels, mask_weights, mtre,
};
use drr::vocab::DrrNode;
use drr::{DrrError, Renderer, Volume, output};

use crate::args::{IntensityArg, MetricArg, Pyramid, RegisterArgs, RenderArgs, ScoreOn, StageList};
use crate::job::{Job, job_graph, resolve};
use crate::progress::Bar;
use crate::{Failure, usage};

/// Points inside the body for the parameter scale and the mTRE (and their seed).
const BODY_POINTS: usize = 1000;
const POINTS_SEED: u64 = 7;
/// Soft tissue and bone, not air or lung, in HU; in 1/mm for volumes of attenuation.
const BODY_HU: f32 = -300.0;
const BODY_FRACTION_OF_WATER: f32 = 0.7;

fn pose_of(v: [f64; 6]) -> Pose {
    Pose {
        rotation_deg: [v[0], v[1], v[2]],
        translation_mm: [v[3], v[4], v[5]],
        centre_mm: None,
    }
}

fn metric_of(m: MetricArg) -> Metric {
    match m {
        MetricArg::Ncc => Metric::Ncc,
        MetricArg::Gradncc => Metric::GradNcc,
        MetricArg::Mncc => Metric::MNCC,
        MetricArg::Mi => Metric::MI,
        MetricArg::Nmi => Metric::Mi {
            bins: 32,
            normalized: true,
        },
    }
}

fn intensity_of(i: IntensityArg) -> Intensity {
    match i {
        IntensityArg::Auto => Intensity::Auto,
        IntensityArg::AsStored => Intensity::AsStored,
        IntensityArg::Inverted => Intensity::Inverted,
        IntensityArg::LinearTransmission => Intensity::LinearTransmission,
    }
}

/// The schedule `--stages` names, with the library's default options and the flags' budget,
/// step and seed.
fn stages(args: &RegisterArgs) -> Result<Vec<Stage>, DrrError> {
    let defaults = Stage::default_schedule();
    let (mut cmaes, mut nm) = (CmaesOptions::default(), NelderMeadOptions::default());
    for s in &defaults {
        match s.optimizer {
            Optimizer::Cmaes(o) => cmaes = o,
            Optimizer::NelderMead(o) => nm = o,
        }
    }
    if let Some(n) = args.max_evaluations {
        cmaes.max_evaluations = n;
        nm.max_evaluations = n;
    }
    if let Some(s) = args.sigma {
        cmaes.sigma = s;
    }
    cmaes.seed = args.seed;
    let StageList(list) = &args.stages;
    let mut list: Vec<Stage> = list
        .iter()
        .map(|&(global, factor)| {
            let optimizer = if global {
                Optimizer::Cmaes(cmaes)
            } else {
                Optimizer::NelderMead(nm)
            };
            Stage::new(optimizer).detector_factor(factor)
        })
        .collect();
    if let Some(Pyramid(f)) = &args.pyramid {
        // check_pyramid has matched the counts; the factors were parsed within bounds.
        assign_levels(f, &mut list).map_err(|e| usage(format!("--pyramid: {e}")))?;
    }
    Ok(list)
}

/// The volume pyramid's distinct factors, finest first: renderer `k` (a stage's `level`)
/// marches the volume downsampled `levels[k]` times (level 0: the finest the stages use).
fn volume_levels(args: &RegisterArgs) -> Vec<u32> {
    let mut levels = args
        .pyramid
        .as_ref()
        .map_or(vec![1], |Pyramid(f)| f.clone());
    levels.sort_unstable();
    levels.dedup();
    levels
}

fn check_pyramid(args: &RegisterArgs) -> Result<(), DrrError> {
    if let Some(Pyramid(f)) = &args.pyramid {
        let stages = args.stages.0.len();
        if f.len() != stages {
            return Err(usage(format!(
                "--pyramid: {} factor(s) for {stages} stage(s) of --stages; give one per stage",
                f.len()
            )));
        }
    }
    Ok(())
}

/// Each target's weights: its --target-mask (value / max, 0 ignored) times the --mask-border
/// frame; None where neither is given.
fn masks(args: &RegisterArgs, targets: &[drr::Image]) -> Result<Vec<Option<Vec<f32>>>, DrrError> {
    let m = args.target_masks.len();
    if m != 0 && m != targets.len() {
        return Err(usage(format!(
            "--target-mask: {m} mask(s) for {} target(s); give one per target, in --target's order",
            targets.len()
        )));
    }
    let mut out = Vec::with_capacity(targets.len());
    for (i, t) in targets.iter().enumerate() {
        let name = args.targets[i].display().to_string();
        let mask = match args.target_masks.get(i) {
            Some(path) => Some(
                image2d::read(path, Intensity::AsStored)
                    .map_err(|e| usage(format!("--target-mask: {e}")))?
                    .image,
            ),
            None => None,
        };
        let weights = mask_weights(
            mask.as_ref().map(|m| (&m.data[..], m.rows, m.cols)),
            [t.rows, t.cols],
            &name,
            args.mask_border,
        )
        .map_err(|e| match e {
            MaskError::Border { .. } => usage(format!("--mask-border {}: {e}", args.mask_border)),
            e => usage(format!(
                "--target-mask {}: {e}",
                args.target_masks[i].display()
            )),
        })?;
        out.push(weights);
    }
    Ok(out)
}

/// The volume, views and physics as `render` resolves them from the same flags.
fn resolve_job(args: &RegisterArgs) -> Result<(Job, RenderArgs), DrrError> {
    if args.volume.geometry.pose.is_some() {
        return Err(usage(
            "--pose: drr register starts from --init-pose (and finds the pose)",
        ));
    }
    let render = RenderArgs::of(args.graph.clone(), args.volume.clone());
    let mut job = resolve(&render)?;
    if let Some(p) = args.init_pose {
        job.pose = pose_of(p);
    }
    let (t, v) = (args.targets.len(), job.views.len());
    if t != v {
        return Err(usage(format!(
            "--target: {t} target(s) but the geometry gives {v} view(s); give one view per \
             target (--num-angles {t} with --gantry-angle-spacing, or a --scene with {t} views)"
        )));
    }
    Ok((job, render))
}

/// Bad input names the flag or file it came from; a failed render keeps its error.
fn failure(e: RegisterError, targets: &[PathBuf]) -> DrrError {
    let target = |i: usize| {
        targets
            .get(i)
            .map_or(String::new(), |p| p.display().to_string())
    };
    match e {
        RegisterError::Render(d) => d,
        RegisterError::Renderer { .. } => e.into(),
        RegisterError::NoOverlap { index } => usage(format!(
            "--init-pose: the DRR for --target {} is empty where the target is: the volume is \
             not in that view at the initial pose; check --init-pose and the geometry",
            target(index)
        )),
        RegisterError::TargetSize { index, .. }
        | RegisterError::Target { index, .. }
        | RegisterError::Projection { index, .. } => {
            usage(format!("--target {}: {e}", target(index)))
        }
        RegisterError::NoTargets | RegisterError::Parameter { .. } => usage(e.to_string()),
    }
}

fn check_outputs(args: &RegisterArgs) -> Result<(), DrrError> {
    if let Some(p) = &args.output {
        output::check_dir(p).map_err(|e| usage(format!("--output: {e}")))?;
    }
    if let Some(p) = &args.overlay {
        output::check_dir(p).map_err(|e| usage(format!("--overlay: {e}")))?;
        if !p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
            return Err(usage(format!(
                "--overlay {}: the overlay is a PNG (.png)",
                p.display()
            )));
        }
    }
    Ok(())
}

pub fn register(args: &RegisterArgs) -> Result<(), Failure> {
    check_outputs(args)?;
    check_pyramid(args)?;
    let (job, render) = resolve_job(args)?;
    let mut read = Vec::with_capacity(args.targets.len());
    for path in &args.targets {
        let image = image2d::read(path, intensity_of(args.intensity))
            .map_err(|e| usage(format!("--target: {e}")))?;
        read.push(image);
    }
    let images: Vec<drr::Image> = read.iter().map(|r| r.image.clone()).collect();
    let weights = masks(args, &images)?;
    let targets: Vec<Target> = images
        .into_iter()
        .zip(job.projections())
        .zip(weights)
        .map(|((image, p), w)| {
            let t = Target::new(image, p);
            match w {
                Some(w) => t.with_mask(w),
                None => t,
            }
        })
        .collect();
    let registration = Registration::new(targets, metric_of(args.metric))
        .map_err(|e| failure(e, &args.targets))?
        .initial_pose(job.pose)
        .stages(stages(args)?);
    let conventions: Vec<String> = read.iter().map(|r| r.convention.clone()).collect();
    let converged = match drr::open_opencl(&|_| true) {
        Ok(exec) => run_with(
            &exec,
            args,
            &render,
            &job,
            registration,
            &conventions,
            false,
        ),
        Err(e) if e.is_bad_input() => Err(e),
        Err(e) => {
            eprintln!(
                "warning: {e}\nwarning: registering with drr's CPU reference kernels instead (slow)"
            );
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            run_with(&exec, args, &render, &job, registration, &conventions, true)
        }
    }?;
    if converged {
        Ok(())
    } else {
        Err(Failure::NotConverged)
    }
}

/// Runs the registration on `exec`'s devices and writes its outputs; whether it converged.
fn run_with<B: Backend>(
    exec: &Executor<B>,
    args: &RegisterArgs,
    render: &RenderArgs,
    job: &Job,
    registration: Registration,
    conventions: &[String],
    fallback: bool,
) -> Result<bool, DrrError> {
    let mut notes = Vec::new();
    let graph = job_graph(render, job, &mut notes);
    for note in notes {
        eprintln!("note: {note}");
    }
    drop(graph?);
    let bar = Bar::new();
    let (part, volume_desc) = job.load(None, &bar)?;
    let volume = Arc::new(part.volume);
    let points = body_points(&volume, job);
    let registration = registration.scale(ParamScale::for_points(&points, volume.centre_mm()));
    let chosen = match &args.devices {
        Some(sel) if sel.0.len() > 1 => {
            return Err(usage("--devices: per-rank lists (';') are for mpirun"));
        }
        Some(sel) => Some(
            drr::render::select_devices(exec.devices(), sel.for_rank(0))
                .map_err(|e| usage(format!("--devices: {e}")))?,
        ),
        None => None,
    };
    let max_detector = [
        job.projections().iter().map(|p| p.rows).max().unwrap_or(1),
        job.projections().iter().map(|p| p.cols).max().unwrap_or(1),
    ];
    let setup = || drr::Setup {
        max_detector,
        devices: chosen.as_deref(),
        ..drr::Setup::default()
    };
    let levels = volume_levels(args);
    // Level k's graph: the job's, its volume downsampled levels[k] times.
    let level_graph = |k: usize, g: drr::DrrGraph| drr::register::downsampled(g, levels[k]);
    // The render graph alone (for the host scorer and the overlay's final DRRs): the graph
    // again (it is not Clone), refused where it is a registration graph already.
    let render_graph = || -> Result<drr::DrrGraph, DrrError> {
        let mut g = job_graph(render, job, &mut Vec::new())?;
        let out = g.output;
        if let DrrNode::Similarity(_) = g.node_mut(out) {
            return Err(usage(
                "the graph ends in Similarity: --score-on host and --overlay need a render \
                 graph (drr register adds the Similarity node itself)",
            ));
        }
        Ok(g)
    };
    if args.overlay.is_some() {
        render_graph()?;
    }
    let mut observe = progress_bar(&bar);
    let fail = |e| failure(e, &args.targets);
    let result = match args.score_on {
        ScoreOn::Device => {
            // A frame holds an optimizer step's candidates x views (one launch per brick).
            let batched = || drr::Setup {
                max_batch: registration.batch_views(),
                ..setup()
            };
            let mut scorers = Vec::with_capacity(levels.len());
            for k in 0..levels.len() {
                let graph = level_graph(k, job_graph(render, job, &mut Vec::new())?)?;
                scorers.push(
                    DeviceScorer::with(exec, graph, volume.clone(), &registration, batched())
                        .map_err(fail)?,
                );
            }
            let mut list: Vec<&mut dyn PoseScorer> = scorers
                .iter_mut()
                .map(|s| s as &mut dyn PoseScorer)
                .collect();
            registration
                .run_on_device_observed(&mut list, &mut observe)
                .map_err(fail)?
        }
        ScoreOn::Host => {
            let mut renderers = Vec::with_capacity(levels.len());
            for k in 0..levels.len() {
                let graph = level_graph(k, render_graph()?)?;
                renderers.push(Renderer::with(
                    exec,
                    Arc::new(graph),
                    volume.clone(),
                    setup(),
                )?);
            }
            let mut list: Vec<&mut dyn PoseRenderer> = renderers
                .iter_mut()
                .map(|r| r as &mut dyn PoseRenderer)
                .collect();
            registration
                .run_observed(&mut list, &mut observe)
                .map_err(fail)?
        }
    };
    drr::io::Progress::finish(&bar);
    let mtre = args.true_pose.map(|t| {
        let truth = pose_of(t);
        let c = volume.centre_mm();
        serde_json::json!({
            "true_pose": t,
            "points": points.len(),
            "mtre_3d_mm": mtre::mtre_3d(&points, &truth, &result.pose, c),
            "mtre_projected_mm": job
                .projections()
                .iter()
                .map(|p| mtre::mtre_projected(&points, &truth, &result.pose, c, p))
                .collect::<Vec<_>>(),
        })
    });
    let mut files = Vec::new();
    if let Some(path) = &args.output {
        let mut json = result.to_json();
        json["metric_name"] = registration.metric().name().into();
        json["iterations"] = result
            .stages
            .iter()
            .map(|s| s.iterations)
            .sum::<usize>()
            .into();
        json["initial_pose"] = pose_array(&job.pose).to_vec().into();
        json["score_on"] = format!("{:?}", args.score_on).to_lowercase().into();
        json["volume"] = volume_desc.clone().into();
        json["targets"] = args
            .targets
            .iter()
            .zip(conventions)
            .map(|(p, c)| serde_json::json!({"path": p.display().to_string(), "convention": c}))
            .collect::<Vec<_>>()
            .into();
        if let Some(m) = &mtre {
            json["mtre"] = m.clone();
        }
        let bytes = serde_json::to_vec_pretty(&json).map_err(|e| output::OutputError::Encode {
            path: path.clone(),
            format: "registration JSON",
            source: Box::new(e),
        })?;
        files.push((path.clone(), bytes));
    }
    if let Some(path) = &args.overlay {
        let mut renderer =
            Renderer::with(exec, Arc::new(render_graph()?), volume.clone(), setup())?;
        for (i, t) in registration.targets().iter().enumerate() {
            let drr = renderer.render_posed(&t.projection, &result.pose)?;
            let p = if job.views.len() == 1 {
                path.clone()
            } else {
                output::batch_path(path, i)
            };
            files.push((p, overlay_png(&t.image, &drr)?));
        }
    }
    output::write_atomic_all(&files)?;
    report(args, &result, &volume_desc, mtre.as_ref(), fallback);
    Ok(result.converged)
}

fn pose_array(p: &Pose) -> [f64; 6] {
    let (r, t) = (p.rotation_deg, p.translation_mm);
    [r[0], r[1], r[2], t[0], t[1], t[2]]
}

/// Points inside the body: above -300 HU, or above 0.7 of water's attenuation for a volume
/// of attenuation (`--hu-conversion none`).
fn body_points(volume: &Volume, job: &Job) -> Vec<drr::geometry::Vec3> {
    let threshold = match job.options.hu_conversion {
        Some(drr::scene::HuConversion::None) => {
            BODY_FRACTION_OF_WATER * drr::scene::MU_WATER_PER_MM
        }
        _ => BODY_HU,
    };
    mtre::body_points(volume, BODY_POINTS, threshold, POINTS_SEED)
}

/// A bar per stage, restarted when the stage changes.
fn progress_bar(bar: &Bar) -> impl FnMut(&Progress) + '_ {
    let mut stage = usize::MAX;
    move |p: &Progress| {
        if p.stage != stage {
            if stage != usize::MAX {
                drr::io::Progress::finish(bar);
            }
            stage = p.stage;
            let what = format!("stage {}/{}", p.stage + 1, p.stages);
            drr::io::Progress::start(bar, &what, p.budget as u64);
        }
        drr::io::Progress::advance(bar, p.evaluations.min(p.budget) as u64);
    }
}

fn report(
    args: &RegisterArgs,
    r: &RegistrationResult,
    volume_desc: &str,
    mtre: Option<&serde_json::Value>,
    fallback: bool,
) {
    let p = r.pose_array();
    println!(
        "drr: {} target(s), {} on the {volume_desc}{}: pose \"{:.3} {:.3} {:.3} {:.3} {:.3} {:.3}\", \
         {} {:.5} (from {:.5}), {} evaluations in {:.2} s ({:.1}/s), {}",
        args.targets.len(),
        metric_of(args.metric).name(),
        if fallback {
            " [CPU reference: no OpenCL]"
        } else {
            ""
        },
        p[0],
        p[1],
        p[2],
        p[3],
        p[4],
        p[5],
        metric_of(args.metric).name(),
        r.metric,
        r.initial_metric,
        r.evaluations,
        r.seconds,
        r.evaluations as f64 / r.seconds.max(1e-9),
        r.stop,
    );
    if let Some(m) = mtre {
        println!(
            "drr: mTRE 3D {:.3} mm, projected {} mm",
            m["mtre_3d_mm"].as_f64().unwrap_or(f64::NAN),
            m["mtre_projected_mm"]
        );
    }
    if let Some(path) = &args.output {
        println!("drr: result -> {}", path.display());
    }
    if let Some(path) = &args.overlay {
        println!("drr: overlay -> {}", overlay_name(path, args.targets.len()));
    }
    if !r.converged {
        eprintln!("error: the registration did not converge ({})", r.stop);
    }
}

fn overlay_name(path: &Path, n: usize) -> String {
    if n == 1 {
        path.display().to_string()
    } else {
        output::batch_path(path, 0).display().to_string() + ", ..."
    }
}

/// The target in gray (1st to 99th percentile) with the DRR's strongest edges (the top 8% of
/// its Sobel magnitude) in red, as an RGB PNG.
fn overlay_png(target: &drr::Image, drr: &drr::Image) -> Result<Vec<u8>, DrrError> {
    const EDGE_FRACTION: f64 = 0.08;
    let (rows, cols) = (target.rows, target.cols);
    let sorted = |v: &mut Vec<f64>| v.sort_by(f64::total_cmp);
    let mut t: Vec<f64> = target.data.iter().map(|&v| v as f64).collect();
    let mut s = t.clone();
    sorted(&mut s);
    let (lo, hi) = (s[s.len() / 100], s[(s.len() * 99) / 100]);
    let span = if hi > lo { hi - lo } else { 1.0 };
    t.iter_mut()
        .for_each(|v| *v = ((*v - lo) / span).clamp(0.0, 1.0) * 255.0);
    let d: Vec<f64> = drr.data.iter().map(|&v| v as f64).collect();
    let (gx, gy) = drr::register::metric::sobel(&d, rows, cols);
    let mag: Vec<f64> = gx.iter().zip(&gy).map(|(x, y)| x.hypot(*y)).collect();
    let mut m = mag.clone();
    sorted(&mut m);
    let cut = m[((m.len() as f64) * (1.0 - EDGE_FRACTION)) as usize % m.len()];
    let mut rgb = Vec::with_capacity(rows * cols * 3);
    for (g, e) in t.iter().zip(&mag) {
        let g = *g as u8;
        if *e > cut && *e > 0.0 {
            rgb.extend_from_slice(&[255, 40, 40]);
        } else {
            rgb.extend_from_slice(&[g, g, g]);
        }
    }
    let mut bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut bytes, cols as u32, rows as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let io = |e: png::EncodingError| output::OutputError::Encode {
        path: "overlay".into(),
        format: "PNG",
        source: Box::new(e),
    };
    let mut w = enc.write_header().map_err(io)?;
    w.write_image_data(&rgb).map_err(io)?;
    w.finish().map_err(io)?;
    Ok(bytes)
}
