//! The registration loop: stages of optimizers over poses, each candidate batch rendered in one
//! call and scored against every target.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::cmaes::{self, CmaesOptions};
use super::error::RegisterError;
use super::metric::{Metric, Prepared};
use super::optim::{Outcome, Stop};
use super::scale::ParamScale;
use super::simplex::{self, NelderMeadOptions};
use super::target::Target;
use crate::geometry::{Pose, Projection};
use crate::render::{DrrError, Image, Renderer};
use crate::vocab::View;
use crate::vocab::similarity::{Score, SimilarityTarget};
use drr_engine::Backend;

/// One image to render: a view, and the volume's pose in it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseView {
    pub projection: Projection,
    pub pose: Pose,
}

/// Renders a batch of posed views: all the candidates of an optimizer step, times every
/// target's view. A [`Renderer`] renders them one view a frame, two frames in flight (the
/// host scores every image; [`super::DeviceScorer`] renders a batch as one frame).
pub trait PoseRenderer {
    /// One image per view, in order.
    fn render_batch(&mut self, views: &[PoseView]) -> Result<Vec<Image>, DrrError>;
}

impl<B: Backend> PoseRenderer for Renderer<B> {
    fn render_batch(&mut self, views: &[PoseView]) -> Result<Vec<Image>, DrrError> {
        let centre = self.volume().centre_mm();
        let views: Vec<View> = views
            .iter()
            .map(|v| View {
                projection: v.projection,
                world_from_volume: v.pose.world_from_volume(centre),
            })
            .collect();
        let mut out: Vec<Option<Image>> = vec![None; views.len()];
        self.render_views(&views, |i, image, _| {
            out[i] = Some(image);
            Ok(())
        })?;
        out.into_iter()
            .enumerate()
            .map(|(i, v)| v.ok_or_else(|| DrrError::other(format!("view {i} was not rendered"))))
            .collect()
    }
}

/// Renders a batch of posed views and scores each against its target where it was rendered
/// (a registration graph ending in `Similarity`: see [`super::DeviceScorer`]), so only the
/// scores reach the host.
pub trait PoseScorer {
    /// One score per view, in order; each view's projection is one of its targets'.
    fn score_batch(&mut self, views: &[PoseView]) -> Result<Vec<Score>, DrrError>;
}

/// Any closure over a batch is a renderer too (a custom or simulated renderer).
impl<F: FnMut(&[PoseView]) -> Result<Vec<Image>, DrrError>> PoseRenderer for F {
    fn render_batch(&mut self, views: &[PoseView]) -> Result<Vec<Image>, DrrError> {
        self(views)
    }
}

/// A stage's search.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Optimizer {
    Cmaes(CmaesOptions),
    NelderMead(NelderMeadOptions),
}

impl Optimizer {
    pub fn name(&self) -> &'static str {
        match self {
            Optimizer::Cmaes(_) => "cmaes",
            Optimizer::NelderMead(_) => "nelder-mead",
        }
    }
}

/// One step of the coarse-to-fine schedule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    pub optimizer: Optimizer,
    /// Target pixels averaged into one along each axis (1: the full detector), and the DRRs
    /// rendered on the matching coarser detector: the detector pyramid.
    pub detector_factor: usize,
    /// Which of [`Registration::run`]'s renderers draws this stage: the volume pyramid (e.g. 0
    /// the full volume, 1 a renderer whose graph has `Downsample(factor: 2)`, as
    /// [`super::downsampled`] makes it; `drr register --pyramid`).
    pub level: usize,
}

impl Stage {
    pub fn new(optimizer: Optimizer) -> Stage {
        Stage {
            optimizer,
            detector_factor: 1,
            level: 0,
        }
    }
    pub fn detector_factor(mut self, factor: usize) -> Stage {
        self.detector_factor = factor;
        self
    }
    pub fn level(mut self, level: usize) -> Stage {
        self.level = level;
        self
    }

    /// The default schedule: CMA-ES on a half-size detector for the capture range (sigma 3
    /// units: ~3 degrees and ~5 mm; 12 candidates a generation), then Nelder-Mead at full size
    /// to polish (tolerance 0.02 units: 0.02 degrees, 0.035 mm), both on renderer 0.
    pub fn default_schedule() -> Vec<Stage> {
        vec![
            Stage::new(Optimizer::Cmaes(CmaesOptions {
                population: 12,
                sigma: 3.0,
                max_evaluations: 600,
                tol_x: 0.05,
                tol_f: 1e-5,
                seed: 1,
            }))
            .detector_factor(2),
            Stage::new(Optimizer::NelderMead(NelderMeadOptions {
                step: 0.5,
                max_evaluations: 400,
                tol_x: 0.02,
                tol_f: 1e-6,
            })),
        ]
    }
}

/// What a stage did.
#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    pub optimizer: &'static str,
    pub detector_factor: usize,
    pub level: usize,
    /// Poses evaluated (each renders one image per target); the first stage's include the
    /// check of the initial pose.
    pub evaluations: usize,
    pub iterations: usize,
    pub seconds: f64,
    /// The best similarity (mean over targets) at the stage's resolution.
    pub metric: f64,
    /// The best similarity after each iteration.
    pub history: Vec<f64>,
    pub pose: Pose,
    pub stop: Stop,
    pub converged: bool,
}

/// How a registration ended.
#[derive(Clone, Debug, Serialize)]
pub struct RegistrationResult {
    pub pose: Pose,
    /// The similarity at `pose` (mean over targets), as the last stage measured it.
    pub metric: f64,
    /// The similarity at the initial pose, at the first stage's resolution.
    pub initial_metric: f64,
    /// The best similarity after each iteration of every stage, in order.
    pub history: Vec<f64>,
    /// Poses evaluated in all (the check of the initial pose included).
    pub evaluations: usize,
    /// Images rendered (poses x targets).
    pub renders: usize,
    pub seconds: f64,
    pub stages: Vec<StageReport>,
    /// Whether the last stage (the one that decides the pose) converged; each stage says for
    /// itself in `stages` (a global stage that spent its budget is reported there).
    pub converged: bool,
    pub stop: Stop,
}

impl RegistrationResult {
    /// `[rx, ry, rz, tx, ty, tz]`, degrees and mm, as `--pose` takes it.
    pub fn pose_array(&self) -> [f64; 6] {
        let (r, t) = (self.pose.rotation_deg, self.pose.translation_mm);
        [r[0], r[1], r[2], t[0], t[1], t[2]]
    }

    /// The result as `drr register -o result.json` will write it.
    pub fn to_json(&self) -> serde_json::Value {
        let stages: Vec<serde_json::Value> = self
            .stages
            .iter()
            .map(|s| {
                serde_json::json!({
                    "optimizer": s.optimizer,
                    "detector_factor": s.detector_factor,
                    "level": s.level,
                    "evaluations": s.evaluations,
                    "iterations": s.iterations,
                    "seconds": s.seconds,
                    "metric": s.metric,
                    "converged": s.converged,
                    "stop": s.stop.to_string(),
                })
            })
            .collect();
        serde_json::json!({
            "format": "drr registration 1",
            "pose": self.pose_array(),
            "pose_units": "rx ry rz: degrees about the volume centre, applied x first; tx ty tz: mm",
            "metric": self.metric,
            "initial_metric": self.initial_metric,
            "evaluations": self.evaluations,
            "renders": self.renders,
            "seconds": self.seconds,
            "converged": self.converged,
            "stop": self.stop.to_string(),
            "stages": stages,
            "history": self.history,
        })
    }
}

/// Where a running registration is, for a progress bar.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    pub stage: usize,
    pub stages: usize,
    /// Poses evaluated in this stage so far, and its budget.
    pub evaluations: usize,
    pub budget: usize,
    pub best_metric: f64,
}

/// A registration problem: targets, the metric, the initial pose and the schedule.
#[derive(Clone, Debug)]
pub struct Registration {
    targets: Vec<Target>,
    metric: Metric,
    initial_pose: Pose,
    stages: Vec<Stage>,
    scale: ParamScale,
}

impl Registration {
    /// Checks every target (size against its projection's detector, finite, not constant on
    /// its mask) for `metric`. The default schedule, scale and identity pose apply until set.
    pub fn new(targets: Vec<Target>, metric: Metric) -> Result<Registration, RegisterError> {
        if targets.is_empty() {
            return Err(RegisterError::NoTargets);
        }
        for (i, t) in targets.iter().enumerate() {
            t.prepare(i, metric)?;
        }
        Ok(Registration {
            targets,
            metric,
            initial_pose: Pose::default(),
            stages: Stage::default_schedule(),
            scale: ParamScale::default(),
        })
    }

    pub fn initial_pose(mut self, pose: Pose) -> Registration {
        self.initial_pose = pose;
        self
    }

    pub fn stages(mut self, stages: Vec<Stage>) -> Registration {
        self.stages = stages;
        self
    }

    pub fn scale(mut self, scale: ParamScale) -> Registration {
        self.scale = scale;
        self
    }

    pub fn targets(&self) -> &[Target] {
        &self.targets
    }

    /// Every target of every stage (the detector pyramid's coarse ones included), each with
    /// its projection and the metric at its scale: what a device scorer's `Similarity` node
    /// compares the frames with. A view shared by stages appears once.
    pub fn similarity_targets(&self) -> Vec<SimilarityTarget> {
        let mut out: Vec<SimilarityTarget> = Vec::new();
        for stage in &self.stages {
            let f = stage.detector_factor.max(1);
            let metric = self.metric.at_detector_factor(f);
            for t in &self.targets {
                let coarse = t.coarsened(f);
                if out.iter().any(|o| o.projection == coarse.projection) {
                    continue;
                }
                out.push(SimilarityTarget {
                    projection: coarse.projection,
                    image: coarse.image.data,
                    mask: coarse.mask,
                    metric,
                });
            }
        }
        out
    }

    pub fn metric(&self) -> Metric {
        self.metric
    }

    /// The most views one optimizer step asks for at once: the largest batch of poses (a
    /// CMA-ES population; a simplex's n + 1 starting vertices) times the targets. A device
    /// scorer renders that many in one frame.
    pub fn batch_views(&self) -> usize {
        let poses = self
            .stages
            .iter()
            .map(|s| match s.optimizer {
                // 6 pose parameters; CMA-ES's default population is 4 + 3 ln 6 = 9.
                Optimizer::Cmaes(o) if o.population >= 2 => o.population,
                Optimizer::Cmaes(_) => 9,
                Optimizer::NelderMead(_) => 7,
            })
            .max()
            .unwrap_or(1);
        (poses * self.targets.len()).max(1)
    }

    pub fn stage_list(&self) -> &[Stage] {
        &self.stages
    }

    /// Runs the stages in order, each from the last one's pose. `renderers[stage.level]`
    /// renders a stage (one renderer for a plain schedule) and the host scores its images
    /// (the f64 references of `metric.rs`).
    pub fn run(
        &self,
        renderers: &mut [&mut dyn PoseRenderer],
    ) -> Result<RegistrationResult, RegisterError> {
        self.run_observed(renderers, &mut |_| {})
    }

    /// As [`Registration::run`], telling `observe` after every batch.
    pub fn run_observed(
        &self,
        renderers: &mut [&mut dyn PoseRenderer],
        observe: &mut dyn FnMut(&Progress),
    ) -> Result<RegistrationResult, RegisterError> {
        let levels = renderers
            .iter_mut()
            .map(|r| Level::Host(&mut **r))
            .collect();
        self.run_levels(levels, observe)
    }

    /// As [`Registration::run`], each candidate scored where it is rendered:
    /// `scorers[stage.level]` renders and scores a stage.
    pub fn run_on_device(
        &self,
        scorers: &mut [&mut dyn PoseScorer],
    ) -> Result<RegistrationResult, RegisterError> {
        self.run_on_device_observed(scorers, &mut |_| {})
    }

    /// As [`Registration::run_on_device`], telling `observe` after every batch.
    pub fn run_on_device_observed(
        &self,
        scorers: &mut [&mut dyn PoseScorer],
        observe: &mut dyn FnMut(&Progress),
    ) -> Result<RegistrationResult, RegisterError> {
        let levels = scorers
            .iter_mut()
            .map(|r| Level::Device(&mut **r))
            .collect();
        self.run_levels(levels, observe)
    }

    fn run_levels(
        &self,
        mut renderers: Vec<Level<'_>>,
        observe: &mut dyn FnMut(&Progress),
    ) -> Result<RegistrationResult, RegisterError> {
        let started = Instant::now();
        self.check(renderers.len())?;
        let setups = self.prepare_stages()?;
        let mut x = vec![0.0; 6];
        let (mut evaluations, mut renders) = (0, 0);
        let mut history = Vec::new();
        let mut reports = Vec::with_capacity(self.stages.len());
        let mut initial_metric = f64::NAN;
        for (s, (stage, views)) in self.stages.iter().zip(&setups).enumerate() {
            let stage_started = Instant::now();
            let mut ev = Evaluator {
                renderer: renderers[stage.level].reborrow(),
                views,
                scale: self.scale,
                initial: self.initial_pose,
                stage: s,
                evaluations: 0,
                renders: 0,
                best: f64::NEG_INFINITY,
            };
            if s == 0 {
                initial_metric = ev.check_overlap(&x)?;
            }
            let budget = match stage.optimizer {
                Optimizer::Cmaes(o) => o.max_evaluations,
                Optimizer::NelderMead(o) => o.max_evaluations,
            };
            let progress = |ev: &Evaluator<'_>| Progress {
                stage: s,
                stages: self.stages.len(),
                evaluations: ev.evaluations,
                budget,
                best_metric: ev.best,
            };
            let mut objective = |xs: &[Vec<f64>]| -> Result<Vec<f64>, RegisterError> {
                let losses = ev.losses(xs)?;
                observe(&progress(&ev));
                Ok(losses)
            };
            let outcome: Outcome = match &stage.optimizer {
                Optimizer::Cmaes(o) => cmaes::minimize(&mut objective, &x, o)?,
                Optimizer::NelderMead(o) => simplex::minimize(&mut objective, &x, o)?,
            };
            x = outcome.x.clone();
            evaluations += ev.evaluations;
            renders += ev.renders;
            let stage_history: Vec<f64> = outcome.history.iter().map(|f| -f).collect();
            history.extend_from_slice(&stage_history);
            reports.push(StageReport {
                optimizer: stage.optimizer.name(),
                detector_factor: stage.detector_factor,
                level: stage.level,
                evaluations: ev.evaluations,
                iterations: outcome.iterations,
                seconds: stage_started.elapsed().as_secs_f64(),
                metric: -outcome.f,
                history: stage_history,
                pose: self.scale.pose(&self.initial_pose, &x),
                stop: outcome.stop,
                converged: outcome.stop.converged(),
            });
        }
        let last = reports.last().expect("checked: at least one stage");
        Ok(RegistrationResult {
            pose: last.pose,
            metric: last.metric,
            initial_metric,
            history,
            evaluations,
            renders,
            seconds: started.elapsed().as_secs_f64(),
            converged: last.converged,
            stop: last.stop,
            stages: reports,
        })
    }

    fn check(&self, renderers: usize) -> Result<(), RegisterError> {
        let p = &self.initial_pose;
        for (field, v) in [
            ("initial_pose.rotation_deg", p.rotation_deg),
            ("initial_pose.translation_mm", p.translation_mm),
        ] {
            if v.iter().any(|x| !x.is_finite()) {
                return Err(RegisterError::parameter(
                    field,
                    format!("{v:?} is not finite"),
                ));
            }
        }
        self.scale.check()?;
        if self.stages.is_empty() {
            return Err(RegisterError::parameter("stages", "none given"));
        }
        for (s, stage) in self.stages.iter().enumerate() {
            let field = |f: &str| format!("stages[{s}].{f}");
            if stage.level >= renderers {
                return Err(RegisterError::parameter(
                    field("level"),
                    format!("{}, but {renderers} renderer(s) were given", stage.level),
                ));
            }
            if stage.detector_factor == 0 {
                return Err(RegisterError::parameter(
                    field("detector_factor"),
                    "must be at least 1",
                ));
            }
            let (budget, step, tol) = match stage.optimizer {
                Optimizer::Cmaes(o) => (o.max_evaluations, ("sigma", o.sigma), o.tol_x),
                Optimizer::NelderMead(o) => (o.max_evaluations, ("step", o.step), o.tol_x),
            };
            if budget == 0 {
                return Err(RegisterError::parameter(
                    field("max_evaluations"),
                    "must be at least 1",
                ));
            }
            if !(step.1.is_finite() && step.1 > 0.0) {
                return Err(RegisterError::parameter(
                    field(step.0),
                    format!("{} must be positive and finite", step.1),
                ));
            }
            if !(tol.is_finite() && tol >= 0.0) {
                return Err(RegisterError::parameter(
                    field("tol_x"),
                    format!("{tol} must be >= 0"),
                ));
            }
        }
        Ok(())
    }

    /// Each stage's targets at its detector factor, with the metric set up.
    fn prepare_stages(&self) -> Result<Vec<Vec<(Projection, Prepared)>>, RegisterError> {
        self.stages
            .iter()
            .enumerate()
            .map(|(s, stage)| {
                let f = stage.detector_factor;
                let metric = self.metric.at_detector_factor(f);
                self.targets
                    .iter()
                    .enumerate()
                    .map(|(i, t)| {
                        let coarse = t.coarsened(f);
                        let prepared = coarse.prepare(i, metric).map_err(|e| {
                            RegisterError::parameter(
                                format!("stages[{s}].detector_factor"),
                                format!("{f} leaves targets[{i}] unusable ({e})"),
                            )
                        })?;
                        Ok((coarse.projection, prepared))
                    })
                    .collect()
            })
            .collect()
    }
}

/// What draws a stage: a renderer whose images the host scores, or a device scorer.
enum Level<'r> {
    Host(&'r mut dyn PoseRenderer),
    Device(&'r mut dyn PoseScorer),
}

impl Level<'_> {
    fn reborrow(&mut self) -> Level<'_> {
        match self {
            Level::Host(r) => Level::Host(&mut **r),
            Level::Device(r) => Level::Device(&mut **r),
        }
    }
}

/// Renders and scores batches of candidates for one stage.
struct Evaluator<'r> {
    renderer: Level<'r>,
    views: &'r [(Projection, Prepared)],
    scale: ParamScale,
    initial: Pose,
    stage: usize,
    evaluations: usize,
    renders: usize,
    best: f64,
}

impl Evaluator<'_> {
    /// Every candidate's score for every view, candidate-major. `overlaps` is only measured
    /// on the host when `check_overlap` (the device measures it anyway).
    fn view_scores(
        &mut self,
        xs: &[Vec<f64>],
        check_overlap: bool,
    ) -> Result<Vec<Score>, RegisterError> {
        let requests: Vec<PoseView> = xs
            .iter()
            .flat_map(|x| {
                let pose = self.scale.pose(&self.initial, x);
                self.views.iter().map(move |(projection, _)| PoseView {
                    projection: *projection,
                    pose,
                })
            })
            .collect();
        let stage = self.stage;
        let renderer_error = |message: String| RegisterError::Renderer { stage, message };
        let scores = match &mut self.renderer {
            Level::Host(r) => {
                let images = r.render_batch(&requests)?;
                if images.len() != requests.len() {
                    return Err(renderer_error(format!(
                        "{} images for {} views",
                        images.len(),
                        requests.len()
                    )));
                }
                let v = self.views.len();
                let mut scores = Vec::with_capacity(images.len());
                for (k, (image, want)) in images.iter().zip(&requests).enumerate() {
                    let p = &want.projection;
                    if (image.rows, image.cols) != (p.rows, p.cols)
                        || image.data.len() != p.rows * p.cols
                    {
                        return Err(renderer_error(format!(
                            "image {k} is {}x{} for a {}x{} detector",
                            image.rows, image.cols, p.rows, p.cols
                        )));
                    }
                    let prepared = &self.views[k % v].1;
                    let similarity = prepared.score(&image.data).map_err(|e| {
                        renderer_error(format!("the DRR of targets[{}]: {e}", k % v))
                    })?;
                    scores.push(Score {
                        similarity,
                        overlaps: !check_overlap || prepared.overlaps(&image.data),
                    });
                }
                scores
            }
            Level::Device(r) => {
                let scores = r.score_batch(&requests)?;
                if scores.len() != requests.len() {
                    return Err(renderer_error(format!(
                        "{} scores for {} views",
                        scores.len(),
                        requests.len()
                    )));
                }
                scores
            }
        };
        self.evaluations += xs.len();
        self.renders += requests.len();
        Ok(scores)
    }

    /// The mean similarity over the views of each candidate.
    fn means(&self, scores: &[Score]) -> Vec<f64> {
        let v = self.views.len();
        scores
            .chunks(v)
            .map(|per_view| per_view.iter().map(|s| s.similarity).sum::<f64>() / v as f64)
            .collect()
    }

    /// Losses (negated mean similarity) for the optimizers.
    fn losses(&mut self, xs: &[Vec<f64>]) -> Result<Vec<f64>, RegisterError> {
        let scores = self.view_scores(xs, false)?;
        let means = self.means(&scores);
        for s in &means {
            self.best = self.best.max(*s);
        }
        Ok(means.into_iter().map(|s| -s).collect())
    }

    /// Renders `x` and refuses it when a view's DRR is empty on its target's mask; returns
    /// the similarity there.
    fn check_overlap(&mut self, x: &[f64]) -> Result<f64, RegisterError> {
        let scores = self.view_scores(&[x.to_vec()], true)?;
        if let Some(index) = scores.iter().position(|s| !s.overlaps) {
            return Err(RegisterError::NoOverlap { index });
        }
        let s = self.means(&scores)[0];
        self.best = s;
        Ok(s)
    }
}
