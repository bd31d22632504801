//! The facade apps embed: open devices, load a volume, compile a graph, render frames.

use std::path::Path;
use std::sync::Arc;

use drr_engine::backend::opencl::OpenClBackend;
use drr_engine::backend::sim::{SimBackend, SimDevice};
use drr_engine::{
    Backend, DeviceInfo, Executor, Frame, Graph, GraphError, Plan, PlanError, RunError, Session, SharedSplit,
};

use crate::geometry::{ConeBeam, Pose, Projection};
use crate::vocab::{DrrNode, ImageKind, ImageMeta, Policy, Scene, View};
use crate::volume::{Volume, VolumeError};

pub type DrrGraph = Graph<DrrNode>;

#[derive(Debug, thiserror::Error)]
pub enum DrrError {
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error(transparent)]
    Run(Box<RunError>),
    #[error(transparent)]
    Volume(#[from] VolumeError),
    #[error("{0}")]
    Devices(String),
    #[error("{0}")]
    Invalid(String),
    #[error("{path}: {message}")]
    Io { path: String, message: String },
}

impl From<RunError> for DrrError {
    fn from(e: RunError) -> Self {
        DrrError::Run(Box::new(e))
    }
}

/// The devices `selectors` name (by index, type or name; all when empty), in device order.
pub fn select_devices(
    all: &[DeviceInfo],
    selectors: &[drr_engine::DeviceSelector],
) -> Result<Vec<DeviceInfo>, DrrError> {
    if selectors.is_empty() {
        return Ok(all.to_vec());
    }
    let mut keep = vec![false; all.len()];
    for s in selectors {
        let found = drr_engine::plan::select_devices(s, all);
        if found.is_empty() {
            let have: Vec<String> = all.iter().map(|d| format!("{} ({})", d.label(), d.name)).collect();
            return Err(DrrError::Invalid(format!("no device matches {s:?}; devices: {}", have.join(", "))));
        }
        for d in found {
            keep[all.iter().position(|x| x.id == d.id).expect("listed")] = true;
        }
    }
    Ok(all.iter().zip(keep).filter(|(_, k)| *k).map(|(d, _)| d.clone()).collect())
}

/// Opens every OpenCL device (or those `keep` selects).
pub fn open_opencl(keep: &dyn Fn(&DeviceInfo) -> bool) -> Result<Executor<OpenClBackend>, DrrError> {
    OpenClBackend::open(keep).map(Executor::new).map_err(|e| DrrError::Devices(e.to_string()))
}

/// A simulated workstation for tests and examples: CPU reference kernels, virtual clock.
pub fn open_simulated(devices: Vec<SimDevice>) -> Executor<SimBackend> {
    Executor::new(SimBackend::new(devices))
}

/// Loads and validates a graph file.
pub fn load_graph(path: &Path) -> Result<DrrGraph, DrrError> {
    Ok(Graph::load(path)?)
}

/// Parses a graph from text (`name` labels messages).
pub fn parse_graph(name: &str, text: &str) -> Result<DrrGraph, DrrError> {
    Ok(Graph::parse(name, text)?)
}

/// A rendered image, row-major: `data[row * cols + col]`; row 0 is the detector's top row.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub rows: usize,
    pub cols: usize,
    pub kind: ImageKind,
    /// The window a 16-bit window op used, when it was fixed.
    pub window: Option<(f32, f32)>,
    pub data: Vec<f32>,
}

impl Image {
    pub fn at(&self, row: usize, col: usize) -> f32 {
        self.data[row * self.cols + col]
    }
    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }
    pub fn min(&self) -> f32 {
        self.data.iter().copied().fold(f32::INFINITY, f32::min)
    }
}

/// How a [`Renderer`] is set up.
pub struct Setup<'a> {
    /// The largest detector (rows, cols) its frames will use.
    pub max_detector: [usize; 2],
    /// Devices to place bricks on (default: the graph's `placement`, else every device).
    pub devices: Option<&'a [DeviceInfo]>,
    /// Relative speed of each device (default: measured by a calibration render when the
    /// graph's policy balances load over several devices; equal otherwise).
    pub weights: Option<Vec<f64>>,
    /// Called with (commands done, total) while bricks are uploaded and pre-filtered.
    pub progress: Option<&'a dyn Fn(usize, usize)>,
    /// Bricks laid out over several processes' devices (MPI ranks, see `cluster.rs`): the split
    /// sees every process's devices and weights, and this renderer keeps the bricks of its own
    /// (`devices` are then this process's devices; `weights` are ignored and nothing is
    /// calibrated or rebalanced here).
    pub share: Option<SharedSplit>,
}

impl Default for Setup<'_> {
    fn default() -> Self {
        Setup { max_detector: [512, 512], devices: None, weights: None, progress: None, share: None }
    }
}

/// A graph planned on devices with a volume uploaded: call [`Renderer::render`] per view.
pub struct Renderer<B: Backend> {
    session: Session<B, DrrNode>,
    pub last_frame: Option<FrameStats>,
    trace: crate::trace_hook::TraceHook,
    /// Device weights the bricks were sized by.
    weights: Vec<f64>,
    balancer: Option<Balancer>,
    /// The bricks are a share of a layout over several processes' devices.
    share: Option<SharedSplit>,
}

/// The Dynamic policy: watches each device's render time and re-splits the bricks when the
/// devices finish unevenly for several frames in a row.
#[derive(Clone, Debug)]
pub(crate) struct Balancer {
    threshold: f64,
    frames: u32,
    uneven: u32,
    pub(crate) rebalances: usize,
}

impl Balancer {
    /// The balancer of a graph whose split is Dynamic.
    pub(crate) fn of_graph(graph: &DrrGraph) -> Option<Balancer> {
        let decompose = graph.nodes().find_map(|(_, n)| match &n.node {
            DrrNode::Decompose(d) => Some(d.clone()),
            _ => None,
        });
        decompose.and_then(|d| d.rebalances()).map(|(threshold, frames)| Balancer {
            threshold: threshold as f64,
            frames,
            uneven: 0,
            rebalances: 0,
        })
    }

    /// New weights when it is time to re-split: each device's speed (share / time) from the
    /// last frame.
    fn observe(&mut self, weights: &[f64], devices: &[DeviceInfo], frame: &Frame) -> Option<Vec<f64>> {
        let times = crate::rank::march_time_by_device(frame);
        let time_of = |d: &DeviceInfo| times.iter().find(|(k, _)| *k == d.id.0).map(|t| t.1 as f64);
        let t: Vec<Option<f64>> = devices.iter().map(time_of).collect();
        self.observe_times(weights, &t)
    }

    /// As [`Balancer::observe`], from each device's march time (ns) in the last frame.
    pub(crate) fn observe_times(&mut self, weights: &[f64], t: &[Option<f64>]) -> Option<Vec<f64>> {
        if t.iter().any(|x| x.is_none_or(|v| v <= 0.0)) {
            return None; // a device did no work this frame: nothing to compare
        }
        let t: Vec<f64> = t.iter().flatten().copied().collect();
        let (lo, hi) = t.iter().fold((f64::INFINITY, 0f64), |(a, b), &x| (a.min(x), b.max(x)));
        if (hi - lo) / hi <= self.threshold {
            self.uneven = 0;
            return None;
        }
        self.uneven += 1;
        if self.uneven < self.frames {
            return None;
        }
        self.uneven = 0;
        self.rebalances += 1;
        Some(weights.iter().zip(&t).map(|(w, t)| w / t).collect())
    }
}

/// Timing of the last frame.
#[derive(Clone, Debug)]
pub struct FrameStats {
    pub wall_ns: u64,
    pub commands: usize,
}

impl<B: Backend> Renderer<B> {
    /// Plans `graph` over all of the executor's devices and uploads `volume`; frames may use
    /// detectors up to `max_detector` (rows, cols).
    pub fn new(
        exec: &Executor<B>,
        graph: Arc<DrrGraph>,
        volume: Arc<Volume>,
        max_detector: [usize; 2],
    ) -> Result<Self, DrrError> {
        let devices: Vec<DeviceInfo> = exec.devices().to_vec();
        Renderer::on_devices(exec, graph, volume, max_detector, &devices)
    }

    /// As [`Renderer::new`], placing bricks on `devices` only.
    pub fn on_devices(
        exec: &Executor<B>,
        graph: Arc<DrrGraph>,
        volume: Arc<Volume>,
        max_detector: [usize; 2],
        devices: &[DeviceInfo],
    ) -> Result<Self, DrrError> {
        Renderer::with(exec, graph, volume, Setup { max_detector, devices: Some(devices), ..Setup::default() })
    }

    /// Plans `graph` and uploads `volume` as `setup` says.
    pub fn with(
        exec: &Executor<B>,
        graph: Arc<DrrGraph>,
        volume: Arc<Volume>,
        setup: Setup<'_>,
    ) -> Result<Self, DrrError> {
        let max_detector = setup.max_detector;
        if max_detector.contains(&0) {
            return Err(DrrError::Invalid(format!("detector {max_detector:?} has no pixels")));
        }
        let devices: Vec<DeviceInfo> = match setup.devices {
            Some(d) => d.to_vec(),
            None => select_devices(exec.devices(), &graph.placement.devices)?,
        };
        let decompose = graph.nodes().find_map(|(_, n)| match &n.node {
            DrrNode::Decompose(d) => Some(d.clone()),
            _ => None,
        });
        let weights = match (&setup.share, setup.weights) {
            (Some(share), _) => share.local_weights(&devices),
            (None, Some(w)) if w.len() == devices.len() => w,
            (None, Some(w)) => {
                return Err(DrrError::Invalid(format!("{} weights for {} devices", w.len(), devices.len())));
            }
            (None, None) => {
                let balances =
                    decompose.as_ref().is_some_and(|d| !matches!(d.policy, Policy::Equal | Policy::MemoryBalanced));
                if balances && devices.len() > 1 {
                    crate::rank::weights(&crate::rank::calibrate(exec, &devices))
                } else {
                    vec![1.0; devices.len()]
                }
            }
        };
        // A shared layout is rebalanced by whoever shares it (all processes at once).
        let balancer = if setup.share.is_some() { None } else { Balancer::of_graph(&graph) };
        let scene: Arc<drr_engine::plan::Scene> = Arc::new(Scene { volume, detector: max_detector });
        let share = setup.share;
        let session =
            Renderer::<B>::new_session(exec, graph, &devices, &weights, scene, setup.progress, share.as_ref())?;
        Ok(Renderer {
            trace: crate::trace_hook::TraceHook::from_env(&session),
            session,
            last_frame: None,
            weights,
            balancer,
            share,
        })
    }

    fn new_session(
        exec: &Executor<B>,
        graph: Arc<DrrGraph>,
        devices: &[DeviceInfo],
        weights: &[f64],
        scene: Arc<drr_engine::plan::Scene>,
        progress: Option<&dyn Fn(usize, usize)>,
        share: Option<&SharedSplit>,
    ) -> Result<Session<B, DrrNode>, DrrError> {
        let plan = Plan::build_shared(&graph, devices, weights, &*scene, share)?;
        let none = |_: usize, _: usize| {};
        Ok(Session::with_progress(exec, graph, plan, scene, progress.unwrap_or(&none))?)
    }

    /// The weights the bricks are sized by (device order as in the plan).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The layout shared with other processes, if the bricks are a share of one.
    pub fn share(&self) -> Option<&SharedSplit> {
        self.share.as_ref()
    }

    /// Re-splits a shared layout with new weights for every shared device (all processes must
    /// do the same): plans the bricks again and uploads this process's.
    pub fn reshare(&mut self, weights: Vec<f64>) -> Result<(), DrrError> {
        let Some(share) = &self.share else {
            return Err(DrrError::Invalid("reshare: the bricks are not shared".into()));
        };
        if weights.len() != share.devices.len() {
            return Err(DrrError::Invalid(format!("{} weights for {} devices", weights.len(), share.devices.len())));
        }
        let share = SharedSplit { weights, ..share.clone() };
        let devices = self.session.plan().devices.clone();
        let scene = self.session.scene_arc();
        let exec = self.session.executor().clone();
        let graph = self.session.graph_arc();
        let local = share.local_weights(&devices);
        self.session = Renderer::<B>::new_session(&exec, graph, &devices, &local, scene, None, Some(&share))?;
        self.weights = local;
        self.share = Some(share);
        Ok(())
    }

    /// How many times the Dynamic policy re-split the bricks.
    pub fn rebalances(&self) -> usize {
        self.balancer.as_ref().map_or(0, |b| b.rebalances)
    }

    pub fn plan(&self) -> &Plan {
        self.session.plan()
    }

    pub fn session(&self) -> &Session<B, DrrNode> {
        &self.session
    }

    /// The volume this renderer's bricks hold.
    pub fn volume(&self) -> &Arc<Volume> {
        let scene: &Scene = self.session.scene().downcast_ref().expect("a DRR session's scene");
        &scene.volume
    }

    /// Renders one view and returns the image with every command's record.
    pub fn render_frame(&mut self, projection: &Projection) -> Result<(Image, Frame), DrrError> {
        self.render_view_frame(&View::new(*projection))
    }

    /// Renders the volume in a pose (a registration step): the bricks stay where they are, the
    /// rays move.
    pub fn render_posed(&mut self, projection: &Projection, pose: &Pose) -> Result<Image, DrrError> {
        let view =
            View { projection: *projection, world_from_volume: pose.world_from_volume(self.volume().centre_mm()) };
        self.render_view_frame(&view).map(|(i, _)| i)
    }

    /// Renders a view (projection and volume pose) with every command's record.
    pub fn render_view_frame(&mut self, view: &View) -> Result<(Image, Frame), DrrError> {
        view.projection.validate().map_err(|e| DrrError::Invalid(e.to_string()))?;
        if view.index_transforms(self.volume()).is_none() {
            return Err(DrrError::Invalid("the volume pose is singular".into()));
        }
        let frame = self.session.render(view)?;
        self.trace.push(&frame);
        if let Some(b) = &mut self.balancer {
            let devices = self.session.plan().devices.clone();
            if let Some(w) = b.observe(&self.weights, &devices, &frame) {
                // Re-split: plan the new bricks and upload them; this frame's image stands.
                let total: f64 = w.iter().sum();
                let w: Vec<f64> = w.iter().map(|x| x / total).collect();
                let scene = self.session.scene_arc();
                let exec = self.session.executor().clone();
                let graph = self.session.graph_arc();
                self.session = Renderer::<B>::new_session(&exec, graph, &devices, &w, scene, None, None)?;
                self.weights = w;
            }
        }
        let meta = frame
            .output_meta
            .as_ref()
            .and_then(|m| m.downcast_ref::<ImageMeta>())
            .copied()
            .ok_or_else(|| DrrError::Invalid("the graph's output carries no image shape".into()))?;
        let n = meta.rows * meta.cols;
        let data: Vec<f32> = bytemuck::cast_slice(&frame.output.bytes()[..n * 4]).to_vec();
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(DrrError::Invalid(format!(
                "pixel ({}, {}) is {} (not finite)",
                i / meta.cols,
                i % meta.cols,
                data[i]
            )));
        }
        self.last_frame = Some(FrameStats { wall_ns: frame.wall_ns, commands: frame.records.len() });
        Ok((Image { rows: meta.rows, cols: meta.cols, kind: meta.kind, window: meta.window, data }, frame))
    }

    pub fn render(&mut self, projection: &Projection) -> Result<Image, DrrError> {
        self.render_frame(projection).map(|(i, _)| i)
    }

    pub fn render_cone(&mut self, view: &ConeBeam) -> Result<Image, DrrError> {
        self.render(&view.projection())
    }
}

/// Tracing for embedding apps (`DRR_TRACE`, see `trace_hook.rs`).
impl<B: Backend> Renderer<B> {
    /// Writes every frame rendered so far to the `DRR_TRACE` path (also done on drop); returns
    /// the path, or None when `DRR_TRACE` is unset.
    pub fn flush_trace(&self) -> Result<Option<std::path::PathBuf>, DrrError> {
        self.trace.flush()
    }
}
