//! The device evaluator: candidate poses rendered through a registration graph (a render graph
//! whose output feeds `Similarity`), each scored where it was rendered, so only the
//! similarity's sums cross to the host (a few hundred floats instead of the image). An
//! optimizer step's candidates (times each target's view) are one frame: the batched march
//! renders them in one launch per brick and `Similarity` scores each against its target. The host
//! evaluator ([`super::PoseRenderer`] over a [`Renderer`], scored by `metric.rs`) is the
//! reference it is tested against.

use std::sync::Arc;

use drr_engine::{Backend, Executor};

use super::error::RegisterError;
use super::metric::Metric;
use super::registration::{PoseScorer, PoseView, Registration};
use crate::render::{DrrError, DrrGraph, Renderer, Setup};
use crate::vocab::similarity::{self, Score, ScoredView, Targets};
use crate::vocab::{DrrNode, Meta, Similarity, View};
use crate::volume::Volume;

/// `graph` with a `Similarity(metric)` node on its output, unless it ends in one already (then
/// that node's metric becomes `metric`): a render graph made a registration graph.
pub fn registration_graph(mut graph: DrrGraph, metric: Metric) -> Result<DrrGraph, DrrError> {
    let out = graph.output;
    match graph.node_mut(out) {
        DrrNode::Similarity(s) => s.metric = metric,
        _ => {
            let node = DrrNode::Similarity(Similarity::new(metric));
            graph
                .splice_after(out, 0, "similarity", node)
                .map_err(|source| crate::scene::OptionsError::Insert {
                    node: "similarity",
                    source,
                })?;
        }
    }
    Ok(graph)
}

/// Renders and scores candidates on the devices of a [`Renderer`] over a registration graph
/// whose `Similarity` holds every target of a [`Registration`].
pub struct DeviceScorer<B: Backend> {
    renderer: Renderer<B>,
}

impl<B: Backend> DeviceScorer<B> {
    /// Plans `graph` (made a registration graph for `registration`'s metric, its targets set
    /// from `registration`'s stages) over all of `exec`'s devices and uploads `volume`; a frame
    /// holds an optimizer step's candidates ([`Registration::batch_views`]).
    pub fn new(
        exec: &Executor<B>,
        graph: DrrGraph,
        volume: Arc<Volume>,
        registration: &Registration,
    ) -> Result<Self, RegisterError> {
        let setup = Setup {
            max_batch: registration.batch_views(),
            ..Setup::default()
        };
        DeviceScorer::with(exec, graph, volume, registration, setup)
    }

    /// As [`DeviceScorer::new`] with a renderer set up as `setup` says (its detector is the
    /// largest target's; `setup.max_batch` views a frame, 1: each candidate its own frame).
    pub fn with(
        exec: &Executor<B>,
        graph: DrrGraph,
        volume: Arc<Volume>,
        registration: &Registration,
        setup: Setup<'_>,
    ) -> Result<Self, RegisterError> {
        let mut graph = registration_graph(graph, registration.metric())?;
        let targets = registration.similarity_targets();
        let max_detector = [
            targets.iter().map(|t| t.projection.rows).max().unwrap_or(1),
            targets.iter().map(|t| t.projection.cols).max().unwrap_or(1),
        ];
        let out = graph.output;
        if let DrrNode::Similarity(s) = graph.node_mut(out) {
            s.targets = Targets::new(targets);
        }
        let setup = Setup {
            max_detector,
            ..setup
        };
        let renderer = Renderer::with(exec, Arc::new(graph), volume, setup)?;
        Ok(DeviceScorer { renderer })
    }

    pub fn renderer(&self) -> &Renderer<B> {
        &self.renderer
    }

    /// The residual images (z(DRR) - z(target) on the mask) of `views`, when the graph's
    /// `Similarity` has `residual: true` (None otherwise).
    pub fn residuals(
        &mut self,
        views: &[PoseView],
    ) -> Result<Vec<Option<crate::render::Image>>, DrrError> {
        let mut out = vec![None; views.len()];
        self.frames(views, |i, view, floats| {
            out[i] = similarity::residual(view, floats);
            Ok(())
        })?;
        Ok(out)
    }

    /// Renders `views` in frames of up to the renderer's batch (views of one detector size
    /// together; two frames in flight) and hands each view's similarity output over:
    /// `each(index into views, its results' layout, the frame's floats)`.
    fn frames(
        &mut self,
        views: &[PoseView],
        mut each: impl FnMut(usize, &ScoredView, &[f32]) -> Result<(), DrrError>,
    ) -> Result<(), DrrError> {
        let centre = self.renderer.volume().centre_mm();
        let size = |v: &PoseView| (v.projection.rows, v.projection.cols);
        let mut sizes: Vec<(usize, usize)> = Vec::new();
        for v in views {
            if !sizes.contains(&size(v)) {
                sizes.push(size(v));
            }
        }
        for s in sizes {
            let index: Vec<usize> = (0..views.len()).filter(|&i| size(&views[i]) == s).collect();
            let group: Vec<View> = index
                .iter()
                .map(|&i| View {
                    projection: views[i].projection,
                    world_from_volume: views[i].pose.world_from_volume(centre),
                })
                .collect();
            let mut frames = Vec::new();
            self.renderer.render_frames(&group, |first, frame| {
                frames.push((first, frame));
                Ok(())
            })?;
            for (first, mut frame) in frames {
                let meta = frame
                    .output_meta
                    .as_deref()
                    .and_then(Meta::similarity)
                    .cloned()
                    .ok_or_else(|| {
                        DrrError::other("the registration graph's output is not a Similarity")
                    })?;
                let floats: &[f32] = bytemuck::try_cast_slice(frame.output.bytes())
                    .map_err(|e| DrrError::other(format!("similarity output: {e}")))?;
                for (j, view) in meta.views.iter().enumerate() {
                    let i = index.get(first + j).ok_or_else(|| {
                        DrrError::other(format!(
                            "a frame of {} scores from view {first}, of {} views",
                            meta.views.len(),
                            index.len()
                        ))
                    })?;
                    each(*i, view, floats)?;
                }
                self.renderer
                    .session()
                    .recycle(std::mem::take(&mut frame.output));
            }
        }
        Ok(())
    }
}

impl<B: Backend> PoseScorer for DeviceScorer<B> {
    fn score_batch(&mut self, views: &[PoseView]) -> Result<Vec<Score>, DrrError> {
        let mut scores = vec![None; views.len()];
        self.frames(views, |i, view, floats| {
            let s = similarity::score(view, floats).map_err(DrrError::other)?;
            scores[i] = Some(s);
            Ok(())
        })?;
        scores
            .into_iter()
            .enumerate()
            .map(|(i, s)| s.ok_or_else(|| DrrError::other(format!("view {i} was not scored"))))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::backend::sim::SimDevice;
    use crate::geometry::{ConeBeam, Pose, Projection};
    use crate::register::metric::Prepared;
    use crate::register::{Stage, Target};
    use crate::vocab::On;

    // Not multiples of the work-group or of 8: the grid-stride tails and the histogram's
    // last chunk are exercised.
    const R: usize = 41;
    const C: usize = 47;

    fn projection() -> Projection {
        ConeBeam {
            dim: [R, C],
            detector_size_mm: [420.0, 480.0],
            gantry_angle_deg: 90.0,
            ..ConeBeam::default()
        }
        .projection()
    }

    fn graph(global: &str) -> DrrGraph {
        let text = format!(
            r#"(version: 1, nodes: {{
                "split": Decompose(),
                "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194)]),
                "march": RayMarch(model: Trilinear, step_voxels: 1.0),
                "sum": Composite(),
                "film": GlobalFilter(ops: [{global}]),
            }}, edges: [("split", "mu"), ("mu", "march"), ("march", "sum"), ("sum", "film")])"#
        );
        crate::parse_graph("similarity-test", &text).unwrap()
    }

    fn volume() -> Arc<Volume> {
        Arc::new(crate::phantom::thorax([40, 40, 32]))
    }

    /// A collimator border of 2 px and a "text" box, masked out.
    fn mask() -> Vec<f32> {
        (0..R * C)
            .map(|i| {
                let (r, c) = (i / C, i % C);
                let border = r < 2 || c < 2 || r >= R - 2 || c >= C - 2;
                let text = (4..9).contains(&r) && (25..40).contains(&c);
                if border || text { 0.0 } else { 0.8 }
            })
            .collect()
    }

    const TRUTH: Pose = Pose {
        rotation_deg: [1.0, -2.0, 3.0],
        translation_mm: [4.0, -6.0, 5.0],
        centre_mm: None,
    };
    const MOVED: Pose = Pose {
        rotation_deg: [0.0, 0.0, 0.0],
        translation_mm: [0.0, 0.0, 0.0],
        centre_mm: None,
    };

    fn metrics() -> [Metric; 5] {
        [
            Metric::Ncc,
            Metric::GradNcc,
            Metric::Mncc {
                patch_px: 9,
                stride_px: 2,
                global_weight: 0.4,
            },
            Metric::MI,
            Metric::Mi {
                bins: 16,
                normalized: true,
            },
        ]
    }

    /// A registration whose one target is the DRR at TRUTH (masked), for `metric`.
    fn registration<B: Backend>(exec: &Executor<B>, metric: Metric) -> Registration {
        let mut r = Renderer::new(exec, Arc::new(graph("")), volume(), [R, C]).unwrap();
        let target = r.render_posed(&projection(), &TRUTH).unwrap();
        Registration::new(
            vec![Target::new(target, projection()).with_mask(mask())],
            metric,
        )
        .unwrap()
        .stages(vec![Stage::default_schedule()[1]])
    }

    fn views(poses: &[Pose]) -> Vec<PoseView> {
        poses
            .iter()
            .map(|&pose| PoseView {
                projection: projection(),
                pose,
            })
            .collect()
    }

    const POSES: [Pose; 3] = [
        TRUTH,
        MOVED,
        Pose {
            rotation_deg: [0.0, 4.0, -2.0],
            translation_mm: [-3.0, 2.0, 8.0],
            centre_mm: None,
        },
    ];

    /// The device's score of every metric at every pose against the host's f64 reference on
    /// the image the same backend renders; returns the largest difference per metric.
    fn conformance<B: Backend>(exec: &Executor<B>) -> Vec<f64> {
        let mut host = Renderer::new(exec, Arc::new(graph("")), volume(), [R, C]).unwrap();
        let images: Vec<Vec<f32>> = POSES
            .iter()
            .map(|p| host.render_posed(&projection(), p).unwrap().data)
            .collect();
        let mut worst = Vec::new();
        for metric in metrics() {
            let reg = registration(exec, metric);
            let t = &reg.targets()[0];
            let prepared = Prepared::new(metric, &t.image.data, R, C, t.mask.as_deref()).unwrap();
            let mut scorer = DeviceScorer::new(exec, graph(""), volume(), &reg).unwrap();
            let got = scorer.score_batch(&views(&POSES)).unwrap();
            let mut w = 0f64;
            for (k, (s, image)) in got.iter().zip(&images).enumerate() {
                let want = prepared.score(image).unwrap();
                assert!(s.overlaps, "{} pose {k}", metric.name());
                w = w.max((s.similarity - want).abs());
                eprintln!(
                    "{} pose {k}: device {:.9} host {want:.9}",
                    metric.name(),
                    s.similarity
                );
            }
            // The aligned pose scores best.
            assert!(
                got[0].similarity > got[1].similarity && got[0].similarity > got[2].similarity,
                "{}: {got:?}",
                metric.name()
            );
            worst.push(w);
        }
        worst
    }

    /// Tolerances per metric (Ncc, GradNcc, Mncc, MI, NMI), each a few times what PoCL and the
    /// CPU mirrors measured: f32 partial sums against f64 (moments: ~1e-7; patches: each
    /// patch's two-pass f32 sums over 81 pixels; the histogram: f32 B-spline weights).
    const TOLERANCE: [f64; 5] = [1e-6, 1e-6, 1e-5, 1e-4, 1e-4];

    #[test]
    fn device_scores_match_the_host_references_on_the_simulated_backend() {
        let exec = crate::open_simulated(vec![SimDevice::cpu("sim0")]);
        let worst = conformance(&exec);
        for (m, (w, tol)) in metrics().iter().zip(worst.iter().zip(TOLERANCE)) {
            assert!(*w < tol, "{}: {w} over {tol}", m.name());
        }
    }

    fn opencl() -> Option<Executor<crate::engine::backend::opencl::OpenClBackend>> {
        match crate::open_opencl(&|d| d.id.0 == 0) {
            Ok(e) => Some(e),
            Err(e) if std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1") => {
                eprintln!("skipped (DRR_SKIP_OPENCL=1): {e}");
                None
            }
            Err(e) => panic!("no OpenCL device ({e}); set DRR_SKIP_OPENCL=1 to skip"),
        }
    }

    #[test]
    fn device_scores_on_opencl_match_the_host_references_and_the_cpu_mirrors() {
        let Some(exec) = opencl() else { return };
        let worst = conformance(&exec);
        for (m, (w, tol)) in metrics().iter().zip(worst.iter().zip(TOLERANCE)) {
            assert!(*w < tol, "{}: {w} over {tol}", m.name());
        }
        // The kernels on the device against their CPU mirrors on the host, on the same image
        // (the march on the device in both): the node's whole output, float by float.
        for metric in metrics() {
            let reg = registration(&exec, metric);
            let outputs = |on: On| {
                let mut g = registration_graph(graph(""), metric).unwrap();
                let out = g.output;
                if let DrrNode::Similarity(s) = g.node_mut(out) {
                    s.on = on;
                    s.residual = true;
                }
                let mut scorer = DeviceScorer::new(&exec, g, volume(), &reg).unwrap();
                let mut all = Vec::new();
                scorer
                    .frames(&views(&POSES), |_, view, floats| {
                        all.push(floats[view.at..view.at + view.layout.len].to_vec());
                        Ok(())
                    })
                    .unwrap();
                all
            };
            let (device, mirror) = (outputs(On::Auto), outputs(On::Host));
            for (a, b) in device.iter().flatten().zip(mirror.iter().flatten()) {
                // Sums of up to ~500 f32 terms in the same order; OpenCL's sqrt and division
                // may differ from Rust's by an ulp or two.
                assert!(
                    (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                    "{}: {a} vs {b}",
                    metric.name()
                );
            }
        }
    }

    /// AP (gantry 90) and lateral (gantry 0) of one size: a biplanar frame's two targets.
    fn biplanar() -> [Projection; 2] {
        let lateral = ConeBeam {
            dim: [R, C],
            detector_size_mm: [420.0, 480.0],
            gantry_angle_deg: 0.0,
            ..ConeBeam::default()
        }
        .projection();
        [projection(), lateral]
    }

    /// Every metric's scores (and residuals) of POSES x both biplanar views, rendered as one
    /// batch frame and one view a frame: they must agree (the same march and the same sums,
    /// at other offsets). Returns the largest difference.
    fn batched_equals_single<B: Backend>(exec: &Executor<B>) -> f64 {
        let mut host = Renderer::new(exec, Arc::new(graph("")), volume(), [R, C]).unwrap();
        let [ap, lateral] = biplanar();
        let targets: Vec<Target> = [ap, lateral]
            .iter()
            .map(|p| Target::new(host.render_posed(p, &TRUTH).unwrap(), *p).with_mask(mask()))
            .collect();
        // Candidate-major, as the registration asks: each pose in both views.
        let requests: Vec<PoseView> = POSES
            .iter()
            .flat_map(|&pose| [ap, lateral].map(|projection| PoseView { projection, pose }))
            .collect();
        let mut worst = 0f64;
        for metric in metrics() {
            let reg = Registration::new(targets.clone(), metric)
                .unwrap()
                .stages(vec![Stage::default_schedule()[1]]);
            let scorer = |max_batch: usize| {
                let mut g = registration_graph(graph(""), metric).unwrap();
                let out = g.output;
                if let DrrNode::Similarity(s) = g.node_mut(out) {
                    s.residual = true;
                }
                let setup = Setup {
                    max_batch,
                    ..Setup::default()
                };
                DeviceScorer::with(exec, g, volume(), &reg, setup).unwrap()
            };
            let (mut batched, mut single) = (scorer(requests.len()), scorer(1));
            assert_eq!(batched.renderer().max_batch(), requests.len());
            assert_eq!(single.renderer().max_batch(), 1);
            let (a, b) = (
                batched.score_batch(&requests).unwrap(),
                single.score_batch(&requests).unwrap(),
            );
            for (k, (x, y)) in a.iter().zip(&b).enumerate() {
                assert_eq!(x.overlaps, y.overlaps, "{} view {k}", metric.name());
                worst = worst.max((x.similarity - y.similarity).abs());
            }
            // The aligned pose scores best in both views.
            for v in 0..2 {
                assert!(
                    a[v].similarity > a[2 + v].similarity && a[v].similarity > a[4 + v].similarity,
                    "{}: {a:?}",
                    metric.name()
                );
            }
            let (ra, rb) = (
                batched.residuals(&requests).unwrap(),
                single.residuals(&requests).unwrap(),
            );
            for (x, y) in ra.iter().zip(&rb) {
                let (x, y) = (x.as_ref().unwrap(), y.as_ref().unwrap());
                for (p, q) in x.data.iter().zip(&y.data) {
                    worst = worst.max((p - q).abs() as f64);
                }
            }
        }
        eprintln!("batch frame against single frames: largest difference {worst:e}");
        worst
    }

    #[test]
    fn a_batch_frame_scores_every_candidate_and_view_as_single_frames_do_on_the_sim_backend() {
        let exec = crate::open_simulated(vec![SimDevice::cpu("sim0"), SimDevice::cpu("sim1")]);
        let worst = batched_equals_single(&exec);
        assert!(worst < 1e-6, "{worst}");
    }

    #[test]
    fn a_batch_frame_scores_every_candidate_and_view_as_single_frames_do_on_opencl() {
        // Every OpenCL device (POCL_DEVICES="pthread pthread": the bricks on two).
        let exec = match crate::open_opencl(&|_| true) {
            Ok(e) => e,
            Err(e) if std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1") => {
                eprintln!("skipped (DRR_SKIP_OPENCL=1): {e}");
                return;
            }
            Err(e) => panic!("no OpenCL device ({e}); set DRR_SKIP_OPENCL=1 to skip"),
        };
        eprintln!("{} OpenCL device(s)", exec.devices().len());
        let worst = batched_equals_single(&exec);
        // Measured: 0 on one PoCL device; 7e-7 on two (the tiles of two devices' bricks are
        // added in the batch frame's order; residual values near 1 have an f32 ulp of 1.2e-7).
        assert!(worst < 1e-5, "{worst}");
    }

    #[test]
    fn device_metrics_keep_their_invariances() {
        let exec = crate::open_simulated(vec![SimDevice::cpu("sim0")]);
        let score = |metric: Metric, global: &str| -> Vec<f64> {
            let reg = registration(&exec, metric);
            let mut s = DeviceScorer::new(&exec, graph(global), volume(), &reg).unwrap();
            s.score_batch(&views(&POSES))
                .unwrap()
                .iter()
                .map(|s| s.similarity)
                .collect()
        };
        for metric in metrics() {
            let base = score(metric, "");
            // Gain and offset of the DRR: every metric is invariant (to f32 rounding of the
            // transformed image).
            let scaled = score(metric, "GainOffset(gain: 3.5, offset: 20.0)");
            for (a, b) in base.iter().zip(&scaled) {
                assert!((a - b).abs() < 1e-4, "{}: {a} vs {b}", metric.name());
            }
        }
        // MI against a monotone map (exp(-x), the transmission): its bins are linear in
        // intensity, so they move and MI drops somewhat (measured: 8-13% here), but the
        // aligned pose still scores best.
        let base = score(Metric::MI, "");
        let mapped = score(Metric::MI, "BeerLambert");
        for (a, b) in base.iter().zip(&mapped) {
            assert!((a - b).abs() < 0.15 * a, "MI {a} vs {b}");
        }
        assert!(mapped[0] > mapped[1] && mapped[0] > mapped[2], "{mapped:?}");
        // NCC is not invariant to it: the transmission is darker where the DRR is bright, so
        // the aligned pose anti-correlates (measured: -0.89).
        let ncc = score(Metric::Ncc, "BeerLambert");
        assert!(ncc[0] < -0.8, "{ncc:?}");
    }

    #[test]
    fn the_residual_is_zero_where_aligned_and_shows_the_misalignment() {
        let exec = crate::open_simulated(vec![SimDevice::cpu("sim0")]);
        let reg = registration(&exec, Metric::GradNcc);
        let mut g = registration_graph(graph(""), Metric::GradNcc).unwrap();
        let out = g.output;
        if let DrrNode::Similarity(s) = g.node_mut(out) {
            s.residual = true;
        }
        let mut scorer = DeviceScorer::new(&exec, g, volume(), &reg).unwrap();
        let res = scorer.residuals(&views(&POSES[..2])).unwrap();
        let (aligned, moved) = (res[0].as_ref().unwrap(), res[1].as_ref().unwrap());
        let rms = |i: &crate::render::Image| {
            (i.data.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / i.data.len() as f64).sqrt()
        };
        assert!(rms(aligned) < 1e-4, "{}", rms(aligned));
        assert!(rms(moved) > 0.1, "{}", rms(moved));
        // Off the mask it is 0; on it, z(DRR) - z(target) as the host computes it.
        let m = mask();
        let mut host = Renderer::new(&exec, Arc::new(graph("")), volume(), [R, C]).unwrap();
        let a = host.render_posed(&projection(), &MOVED).unwrap().data;
        let b = &reg.targets()[0].image.data;
        let z = |x: &[f32]| -> Vec<f64> {
            let total: f64 = m.iter().map(|&w| w as f64).sum();
            let mean = x
                .iter()
                .zip(&m)
                .map(|(v, w)| *v as f64 * *w as f64)
                .sum::<f64>()
                / total;
            let var = x
                .iter()
                .zip(&m)
                .map(|(v, w)| *w as f64 * (*v as f64 - mean).powi(2))
                .sum::<f64>()
                / total;
            x.iter().map(|v| (*v as f64 - mean) / var.sqrt()).collect()
        };
        let (za, zb) = (z(&a), z(b));
        for i in 0..R * C {
            let want = if m[i] > 0.0 { za[i] - zb[i] } else { 0.0 };
            assert!((moved.data[i] as f64 - want).abs() < 1e-4, "pixel {i}");
        }
    }

    #[test]
    fn a_frame_of_no_targets_view_and_a_graph_without_targets_are_refused() {
        let exec = crate::open_simulated(vec![SimDevice::cpu("sim0")]);
        let reg = registration(&exec, Metric::Ncc);
        let mut scorer = DeviceScorer::new(&exec, graph(""), volume(), &reg).unwrap();
        let mut other = views(&[TRUTH]);
        other[0].projection.source = crate::geometry::Source::Point([900.0, 0.0, 0.0]);
        let err = scorer.score_batch(&other).unwrap_err().to_string();
        assert!(err.contains("none of the 1 targets' views"), "{err}");
        // Planned without targets (as `drr render` would a registration graph).
        let g = registration_graph(graph(""), Metric::Ncc).unwrap();
        let err = Renderer::new(&exec, Arc::new(g), volume(), [R, C])
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("Similarity has no targets"), "{err}");
    }
}
