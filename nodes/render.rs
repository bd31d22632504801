//! The facade apps embed: open devices, load a volume, compile a graph, render frames.

use std::path::Path;
use std::sync::Arc;

use drr_engine::backend::opencl::OpenClBackend;
use drr_engine::backend::sim::{SimBackend, SimDevice};
use drr_engine::{
    Backend, BackendError, DeviceId, DeviceInfo, DeviceKind, Executor, Frame, Graph, Placement,
    Plan, RunError, Session, SharedSplit,
};

use crate::calibration::DeviceSpeed;
use crate::geometry::{ConeBeam, GeometryError, Pose, Projection};
use crate::vocab::{Drr, DrrNode, ImageKind, ImageMeta, Meta, Policy, Subject, View, ViewBatch};
use crate::volume::Volume;

mod error;
pub use error::{DrrError, Report, SetupError};

pub type DrrGraph = Graph<DrrNode>;

/// What a frame's output becomes: `take(renderer, frame, views in the frame)`, called once per
/// frame in the order of the views.
type Take<'a, R, T> = &'a mut dyn FnMut(&mut R, &mut Frame<Drr>, usize) -> Result<T, DrrError>;

/// Something the renderer worked around; apps can show it ([`Renderer::warnings`]).
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// The bricks did not fit the graph's layout, and the Auto policy fell back (at plan time).
    PlanFallback { how: String },
    /// `device` ran out of memory (setting up bricks, or in a frame): the bricks were re-planned
    /// as if it had `budget_bytes`.
    OutOfMemory {
        device: String,
        needed_bytes: u64,
        held_bytes: Option<u64>,
        budget_bytes: u64,
        detail: String,
    },
    /// `device` was lost: the bricks were re-planned on `remaining` (a frame it broke is
    /// rendered again).
    DeviceLost {
        device: String,
        detail: String,
        remaining: Vec<String>,
    },
    /// Nothing could be planned on `device` once it ran out of memory: rendering goes on
    /// without it.
    DeviceDropped {
        device: String,
        reason: String,
        remaining: Vec<String>,
    },
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Warning::PlanFallback { how } => {
                write!(f, "the bricks did not fit as the graph asks: {how}")
            }
            Warning::OutOfMemory {
                device,
                needed_bytes,
                held_bytes,
                budget_bytes,
                detail,
            } => {
                write!(
                    f,
                    "{device} ran out of memory ({detail}); the plan needed {needed_bytes} B on it"
                )?;
                if let Some(h) = held_bytes {
                    write!(f, " and had {h} B of it allocated")?;
                }
                write!(f, "; re-planned with {budget_bytes} B for {device}")
            }
            Warning::DeviceLost {
                device,
                detail,
                remaining,
            } => {
                write!(
                    f,
                    "{device} was lost ({detail}); re-planned on {}",
                    remaining.join(", ")
                )
            }
            Warning::DeviceDropped {
                device,
                reason,
                remaining,
            } => {
                write!(
                    f,
                    "{device} left out ({reason}); rendering on {}",
                    remaining.join(", ")
                )
            }
        }
    }
}

/// What a failed run says about a device that can be planned around.
enum DeviceFault {
    Lost {
        device: DeviceInfo,
        detail: String,
    },
    /// `what`: the resource (or, when the failure surfaced in a command, the instance).
    OutOfMemory {
        device: DeviceInfo,
        what: String,
        detail: String,
    },
}

fn device_fault(e: &RunError, devices: &[DeviceInfo]) -> Option<DeviceFault> {
    let (what, device, source) = match e {
        RunError::Alloc {
            label,
            device,
            source,
        }
        | RunError::Device {
            label,
            device,
            source,
        } => (label, device, source),
        _ => return None,
    };
    let device = devices.iter().find(|d| d.label() == *device)?.clone();
    match source {
        BackendError::DeviceLost { detail, .. } => Some(DeviceFault::Lost {
            device,
            detail: detail.clone(),
        }),
        BackendError::OutOfMemory { detail, .. } => Some(DeviceFault::OutOfMemory {
            device,
            what: what.clone(),
            detail: detail.clone(),
        }),
        _ => None,
    }
}

fn labels(devices: &[DeviceInfo]) -> Vec<String> {
    devices.iter().map(|d| d.label()).collect()
}

/// The devices a session is re-planned on after faults, and what happened to each.
struct Recovery<'w> {
    devices: Vec<DeviceInfo>,
    weights: Vec<f64>,
    /// One line per fault, for the error when no device is left.
    failures: Vec<String>,
    warnings: &'w mut Vec<Warning>,
    /// The device whose memory budget was cut last: dropped if nothing fits it any more.
    cut: Option<(DeviceId, String)>,
}

impl Recovery<'_> {
    fn remove(&mut self, d: DeviceId) -> Option<DeviceInfo> {
        let k = self.devices.iter().position(|x| x.id == d)?;
        self.weights.remove(k);
        Some(self.devices.remove(k))
    }

    /// Takes `fault` into account; `needed` is what the failed plan put on each device and
    /// `held` what the device had allocated when it failed and the size that failed (if known).
    fn absorb(&mut self, fault: DeviceFault, needed: &[(DeviceId, u64)], held: Option<(u64, u64)>) {
        self.cut = None;
        match fault {
            DeviceFault::Lost { device, detail } => {
                self.remove(device.id);
                self.failures
                    .push(format!("{} was lost ({detail})", device.label()));
                self.warnings.push(Warning::DeviceLost {
                    device: device.label(),
                    detail,
                    remaining: labels(&self.devices),
                });
            }
            DeviceFault::OutOfMemory {
                device,
                what,
                detail,
            } => {
                let label = device.label();
                let needed_bytes = needed
                    .iter()
                    .find(|(d, _)| *d == device.id)
                    .map_or(0, |x| x.1);
                self.failures.push(format!(
                    "{label} ran out of memory at {what} ({detail}); the plan needed {needed_bytes} B on it{}",
                    held.map_or(String::new(), |h| format!(", {} B were allocated", h.0))
                ));
                // Its free memory lies between what it held and that plus the failed request;
                // shrink by a quarter at least, so re-plans end.
                let known = device.global_mem_bytes;
                let guess = held.map_or(needed_bytes / 2, |(held, failed)| held + failed / 2);
                let budget_bytes = guess.min(known / 4 * 3);
                if budget_bytes == 0 {
                    self.remove(device.id);
                    self.warnings.push(Warning::DeviceDropped {
                        device: label,
                        reason: format!("out of memory: {detail}"),
                        remaining: labels(&self.devices),
                    });
                    return;
                }
                if let Some(d) = self.devices.iter_mut().find(|x| x.id == device.id) {
                    d.global_mem_bytes = budget_bytes;
                    d.max_alloc_bytes = d.max_alloc_bytes.min(budget_bytes);
                }
                self.warnings.push(Warning::OutOfMemory {
                    device: label,
                    needed_bytes,
                    held_bytes: held.map(|h| h.0),
                    budget_bytes,
                    detail: detail.clone(),
                });
                self.cut = Some((device.id, format!("out of memory at {what} ({detail})")));
            }
        }
    }

    fn exhausted(self) -> DrrError {
        DrrError::NoDeviceLeft(self.failures)
    }
}

/// One word of a device list: `gpu`, `cpu` or `accelerator` (a type, any case), a number (an
/// index), anything else a part of a name.
pub fn device_selector(word: &str) -> drr_engine::DeviceSelector {
    use drr_engine::{DeviceKind, DeviceSelector};
    let word = word.trim();
    match word.to_ascii_lowercase().as_str() {
        "gpu" => DeviceSelector::Kind(DeviceKind::Gpu),
        "cpu" => DeviceSelector::Kind(DeviceKind::Cpu),
        "accelerator" => DeviceSelector::Kind(DeviceKind::Accelerator),
        other => other.parse::<usize>().map_or(
            DeviceSelector::Name(word.to_string()),
            DeviceSelector::Index,
        ),
    }
}

/// A comma-separated device list (`"0,2"`, `"gpu,cpu"`), as `drr render --devices` takes it.
pub fn parse_device_list(s: &str) -> Result<Vec<drr_engine::DeviceSelector>, String> {
    let v: Vec<_> = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(device_selector)
        .collect();
    if v.is_empty() {
        Err(format!("\"{s}\" names no device"))
    } else {
        Ok(v)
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
            let have: Vec<String> = all
                .iter()
                .map(|d| format!("{} ({})", d.label(), d.name))
                .collect();
            return Err(SetupError::NoDevice {
                selector: format!("{s:?}"),
                devices: have,
            }
            .into());
        }
        for d in found {
            keep[all.iter().position(|x| x.id == d.id).expect("listed")] = true;
        }
    }
    Ok(all
        .iter()
        .zip(keep)
        .filter(|(_, k)| *k)
        .map(|(d, _)| d.clone())
        .collect())
}

/// Opens every OpenCL device (or those `keep` selects).
pub fn open_opencl(
    keep: &dyn Fn(&DeviceInfo) -> bool,
) -> Result<Executor<OpenClBackend>, DrrError> {
    use drr_engine::backend::opencl::OpenError;
    OpenClBackend::open(keep)
        .map(Executor::new)
        .map_err(|e| match e {
            // A mistyped DRR_FAULT is bad input, not a missing OpenCL runtime.
            OpenError::Fault(message) => DrrError::FaultSpec(message),
            OpenError::Backend(e) => DrrError::Devices(e),
        })
}

/// How fast each of `devices` renders: the calibration probe ([`crate::calibration`]) rendered
/// on each alone.
pub fn calibrate<B: Backend>(exec: &Executor<B>, devices: &[DeviceInfo]) -> Vec<DeviceSpeed> {
    crate::calibration::calibrate(devices, |probe, device| {
        let setup = Setup {
            max_detector: probe.detector(),
            devices: Some(std::slice::from_ref(device)),
            weights: Some(vec![1.0]),
            ..Setup::default()
        };
        let mut r = Renderer::with(exec, probe.graph.clone(), probe.volume.clone(), setup)?;
        r.render(&probe.projection)?;
        (0..probe.frames)
            .map(|_| r.render_frame(&probe.projection).map(|(_, f)| f))
            .collect::<Result<Vec<_>, DrrError>>()
    })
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
    /// The most views a frame renders ([`Renderer::render_batch`]): tiles and images are sized
    /// for this many. 1 (the default) renders one view a frame. A graph whose filters look at a
    /// whole image (blurs, automatic windows) renders one view a frame whatever this says.
    pub max_batch: usize,
    /// Bricks laid out over several processes' devices (MPI ranks, see `nodes/cluster/`): the split
    /// sees every process's devices and weights, and this renderer keeps the bricks of its own
    /// (`devices` are then this process's devices; `weights` are ignored and nothing is
    /// calibrated or rebalanced here).
    pub share: Option<SharedSplit>,
}

impl Default for Setup<'_> {
    fn default() -> Self {
        Setup {
            max_detector: [512, 512],
            devices: None,
            weights: None,
            progress: None,
            max_batch: 1,
            share: None,
        }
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
    warnings: Vec<Warning>,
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
        decompose
            .and_then(|d| d.rebalances())
            .map(|(threshold, frames)| Balancer {
                threshold: threshold as f64,
                frames,
                uneven: 0,
                rebalances: 0,
            })
    }

    /// New weights when it is time to re-split: each device's speed (share / time) from the
    /// last frame.
    fn observe(
        &mut self,
        weights: &[f64],
        devices: &[DeviceInfo],
        frame: &Frame<Drr>,
    ) -> Option<Vec<f64>> {
        let times = crate::calibration::march_time_by_device(frame);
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
        let (lo, hi) = t
            .iter()
            .fold((f64::INFINITY, 0f64), |(a, b), &x| (a.min(x), b.max(x)));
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
        Renderer::with(
            exec,
            graph,
            volume,
            Setup {
                max_detector,
                devices: Some(devices),
                ..Setup::default()
            },
        )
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
            return Err(SetupError::NoPixels {
                rows: max_detector[0],
                cols: max_detector[1],
            }
            .into());
        }
        let devices: Vec<DeviceInfo> = match setup.devices {
            Some(d) => d.to_vec(),
            None => select_devices(exec.devices(), &graph.placement.devices)?,
        };
        // Where only CPUs render, the bricks are converted and stored on the host in one pass
        // (vocab/stored.rs): the device's memory is the host's, its kernels the same cores.
        let graph = if devices.iter().all(|d| d.kind == DeviceKind::Cpu) {
            crate::vocab::convert_on_host(&graph).map_or(graph, Arc::new)
        } else {
            graph
        };
        let decompose = graph.nodes().find_map(|(_, n)| match &n.node {
            DrrNode::Decompose(d) => Some(d.clone()),
            _ => None,
        });
        let weights = match (&setup.share, setup.weights) {
            (Some(share), _) => share.local_weights(&devices),
            (None, Some(w)) if w.len() == devices.len() => w,
            (None, Some(w)) => {
                return Err(SetupError::Weights {
                    weights: w.len(),
                    devices: devices.len(),
                }
                .into());
            }
            (None, None) => {
                let balances = decompose
                    .as_ref()
                    .is_some_and(|d| !matches!(d.policy, Policy::Equal | Policy::MemoryBalanced));
                if balances && devices.len() > 1 {
                    crate::calibration::weights(&calibrate(exec, &devices))
                } else {
                    vec![1.0; devices.len()]
                }
            }
        };
        // A shared layout is rebalanced by whoever shares it (all processes at once).
        let balancer = if setup.share.is_some() {
            None
        } else {
            Balancer::of_graph(&graph)
        };
        if setup.max_batch == 0 {
            return Err(SetupError::NoBatch.into());
        }
        let batches = graph.nodes().all(|(_, n)| n.node.batches());
        let subject = Arc::new(Subject {
            volume,
            detector: max_detector,
            batch: if batches { setup.max_batch } else { 1 },
        });
        let mut warnings = Vec::new();
        let share = setup.share;
        let (session, weights) = match &share {
            // A layout shared with other processes is planned as they plan it: no re-planning.
            Some(sh) => {
                let session = Renderer::<B>::new_session(
                    exec,
                    graph,
                    &devices,
                    &weights,
                    subject,
                    setup.progress,
                    Some(sh),
                )?;
                (session, weights)
            }
            None => {
                let recovery = Recovery {
                    devices,
                    weights,
                    failures: Vec::new(),
                    warnings: &mut warnings,
                    cut: None,
                };
                Renderer::<B>::open_session(exec, graph, subject, setup.progress, recovery)?
            }
        };
        Ok(Renderer {
            trace: crate::trace_hook::TraceHook::from_env(&session),
            session,
            last_frame: None,
            weights,
            balancer,
            warnings,
            share,
        })
    }

    /// Plans a share of a layout over several processes' devices and sets it up.
    fn new_session(
        exec: &Executor<B>,
        graph: Arc<DrrGraph>,
        devices: &[DeviceInfo],
        weights: &[f64],
        subject: Arc<Subject>,
        progress: Option<&dyn Fn(usize, usize)>,
        share: Option<&SharedSplit>,
    ) -> Result<Session<B, DrrNode>, DrrError> {
        let plan = Plan::build_shared(&graph, devices, weights, &*subject, share)?;
        let none = |_: usize, _: usize| {};
        Ok(Session::with_progress(
            exec,
            graph,
            plan,
            subject,
            progress.unwrap_or(&none),
        )?)
    }

    /// Plans the graph on `r`'s devices and sets it up. A device that runs out of memory
    /// meanwhile gets a smaller budget (as much as it held, and at most three quarters of what
    /// was assumed), so the Auto policy moves bricks to other devices or streams them; when
    /// nothing fits it any more it is left out, as is a device that is lost. Each step is a
    /// warning; with no device left, the error says what happened on each.
    fn open_session(
        exec: &Executor<B>,
        graph: Arc<DrrGraph>,
        subject: Arc<Subject>,
        progress: Option<&dyn Fn(usize, usize)>,
        mut r: Recovery<'_>,
    ) -> Result<(Session<B, DrrNode>, Vec<f64>), DrrError> {
        let none = |_: usize, _: usize| {};
        // Each fault removes a device or cuts its budget by a quarter at least.
        for _ in 0..8 * r.devices.len() + 1 {
            if r.devices.is_empty() {
                break;
            }
            let plan = match Plan::build(&graph, &r.devices, &r.weights, &*subject) {
                Ok(p) => p,
                Err(e) => match r.cut.take() {
                    Some((d, why)) => {
                        let gone = r.remove(d).map_or("?".into(), |g| g.label());
                        r.failures.push(format!(
                            "{gone}: nothing fits what is left of its memory ({e})"
                        ));
                        r.warnings.push(Warning::DeviceDropped {
                            device: gone,
                            reason: format!("{why}; {e}"),
                            remaining: labels(&r.devices),
                        });
                        continue;
                    }
                    None if r.failures.is_empty() => return Err(e.into()),
                    None => {
                        r.failures.push(e.to_string());
                        return Err(r.exhausted());
                    }
                },
            };
            if let Some(how) = &plan.fallback {
                let w = Warning::PlanFallback { how: how.clone() };
                if !r.warnings.contains(&w) {
                    r.warnings.push(w);
                }
            }
            // What the plan allocates, in order, to tell how much a failing device held.
            let allocs: Vec<(String, Placement, u64)> = plan
                .resources
                .iter()
                .map(|x| (x.label.clone(), x.placement, x.desc.bytes() as u64))
                .collect();
            let needed = plan.memory_by_device();
            let e = match Session::with_progress(
                exec,
                graph.clone(),
                plan,
                subject.clone(),
                progress.unwrap_or(&none),
            ) {
                Ok(session) => return Ok((session, r.weights)),
                Err(e) => e,
            };
            let Some(fault) = device_fault(&e, &r.devices) else {
                return Err(e.into());
            };
            let held = match (&e, &fault) {
                (RunError::Alloc { label, .. }, DeviceFault::OutOfMemory { device, .. }) => {
                    let at = allocs.iter().position(|a| a.0 == *label);
                    at.map(|k| {
                        let mine = allocs[..k]
                            .iter()
                            .filter(|a| a.1 == Placement::Device(device.id));
                        (mine.map(|a| a.2).sum(), allocs[k].2)
                    })
                }
                _ => None,
            };
            r.absorb(fault, &needed, held);
        }
        Err(r.exhausted())
    }

    /// Warnings about what the renderer worked around so far (memory fallbacks, lost devices).
    pub fn warnings(&self) -> &[Warning] {
        &self.warnings
    }

    /// The warnings since the last call, for apps that report them as they come.
    pub fn take_warnings(&mut self) -> Vec<Warning> {
        std::mem::take(&mut self.warnings)
    }

    /// Runs a frame (of a [`View`] or a [`ViewBatch`]); when a device is lost (or runs out of
    /// memory) in it, re-plans the bricks without it (or with less of it), uploads them again
    /// and renders the frame again.
    fn render_recovering(&mut self, view: &ViewBatch) -> Result<Frame<Drr>, DrrError> {
        let mut failures = Vec::new();
        loop {
            let e = match self.session.render(view) {
                Ok(frame) => return Ok(frame),
                Err(e) => e,
            };
            let plan = self.session.plan();
            let Some(fault) = device_fault(&e, &plan.devices) else {
                return Err(e.into());
            };
            if failures.len() > 2 * plan.devices.len() {
                return Err(e.into());
            }
            let needed = plan.memory_by_device();
            let mut r = Recovery {
                devices: plan.devices.clone(),
                weights: self.weights.clone(),
                failures,
                warnings: &mut self.warnings,
                cut: None,
            };
            r.absorb(fault, &needed, None);
            let (exec, graph, subject) = (
                self.session.executor().clone(),
                self.session.graph_arc(),
                self.session.subject_arc(),
            );
            failures = r.failures.clone();
            let (session, weights) = Renderer::<B>::open_session(&exec, graph, subject, None, r)?;
            self.session = session;
            self.weights = weights;
        }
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
            return Err(SetupError::NotShared.into());
        };
        if weights.len() != share.devices.len() {
            return Err(SetupError::Weights {
                weights: weights.len(),
                devices: share.devices.len(),
            }
            .into());
        }
        let share = SharedSplit {
            weights,
            ..share.clone()
        };
        let devices = self.session.plan().devices.clone();
        let subject = self.session.subject_arc();
        let exec = self.session.executor().clone();
        let graph = self.session.graph_arc();
        let local = share.local_weights(&devices);
        self.session = Renderer::<B>::new_session(
            &exec,
            graph,
            &devices,
            &local,
            subject,
            None,
            Some(&share),
        )?;
        self.weights = local;
        self.share = Some(share);
        Ok(())
    }

    /// How many times the Dynamic policy re-split the bricks.
    pub fn rebalances(&self) -> usize {
        self.balancer.as_ref().map_or(0, |b| b.rebalances)
    }

    pub fn plan(&self) -> &Plan<Drr> {
        self.session.plan()
    }

    pub fn session(&self) -> &Session<B, DrrNode> {
        &self.session
    }

    /// The volume this renderer's bricks hold.
    pub fn volume(&self) -> &Arc<Volume> {
        &self.session.subject().volume
    }

    /// Renders one view and returns the image with every command's record.
    pub fn render_frame(
        &mut self,
        projection: &Projection,
    ) -> Result<(Image, Frame<Drr>), DrrError> {
        self.render_view_frame(&View::new(*projection))
    }

    /// Renders the volume in a pose (a registration step): the bricks stay where they are, the
    /// rays move.
    pub fn render_posed(
        &mut self,
        projection: &Projection,
        pose: &Pose,
    ) -> Result<Image, DrrError> {
        let view = View {
            projection: *projection,
            world_from_volume: pose.world_from_volume(self.volume().centre_mm()),
        };
        self.render_view_frame(&view).map(|(i, _)| i)
    }

    /// Renders a view (projection and volume pose) with every command's record (the output
    /// bytes are the image's: the frame's `output` is empty).
    pub fn render_view_frame(&mut self, view: &View) -> Result<(Image, Frame<Drr>), DrrError> {
        let (mut images, frame) =
            self.render_batch_frame_with(std::slice::from_ref(view), &mut Self::take_images)?;
        Ok((images.pop().expect("one image a view"), frame))
    }

    /// Renders `views` in order and hands each image to `each(index, image, frame)` as it is
    /// done. Two frames are in flight, so the devices march the next view while the host
    /// takes the last one's tiles, adds them and checks the result: a sweep's or a batch of
    /// poses' throughput, where [`Renderer::render_view_frame`] gives one view's latency. The
    /// images are those of rendering the views one by one. A frame that fails is rendered
    /// again alone, with the recovery that path has (a lost device is planned out).
    pub fn render_views(
        &mut self,
        views: &[View],
        mut each: impl FnMut(usize, Image, Frame<Drr>) -> Result<(), DrrError>,
    ) -> Result<(), DrrError> {
        self.render_one_by_one(
            views,
            &mut Self::take_images,
            &mut |i, mut images, frame| each(i, images.pop().expect("one image a view"), frame),
        )
    }

    /// As [`Renderer::render_batches`] for a graph whose output is not an image (a
    /// registration graph ending in `Similarity`): `views` (of one detector size) in frames of
    /// [`Renderer::max_batch`], two in flight, each frame handed over as `each(index of its
    /// first view, frame)` with its output bytes and metadata in it. Hand the bytes back with
    /// `session().recycle(frame.output)` once read.
    pub fn render_frames(
        &mut self,
        views: &[View],
        mut each: impl FnMut(usize, Frame<Drr>) -> Result<(), DrrError>,
    ) -> Result<(), DrrError> {
        self.check_batch(views)?;
        let size = self.max_batch();
        let batches: Vec<&[View]> = views.chunks(size).collect();
        let r = self.render_queued(&batches, &mut |_, _, _| Ok(()), &mut |i, (), frame| {
            each(i * size, frame)
        });
        while self.session.finish().is_some() {}
        r
    }

    /// Renders `views` (of one detector size) in frames of [`Renderer::max_batch`] views, two
    /// in flight (as [`Renderer::render_batches`]), each frame's images copied from its output
    /// straight into their slots of `out` (the views' images one after the other, rows x cols
    /// pixels each: a NumPy stack), the output handed back to the session for a later frame;
    /// `each(index of the frame's first view, frame)` gets the records. Each pixel is copied
    /// once: a frame's images are added up in the session's output buffer, which the frame
    /// after next reuses, so they cannot stay there.
    pub fn render_views_into(
        &mut self,
        views: &[View],
        out: &mut [f32],
        mut each: impl FnMut(usize, Frame<Drr>) -> Result<(), DrrError>,
    ) -> Result<(), DrrError> {
        self.check_batch(views)?;
        let n = views
            .first()
            .map_or(0, |v| v.projection.rows * v.projection.cols);
        if out.len() != n * views.len() {
            return Err(SetupError::Batch(format!(
                "{} views of {n} pixels need {} floats, the output has {}",
                views.len(),
                n * views.len(),
                out.len()
            ))
            .into());
        }
        let size = self.max_batch();
        let batches: Vec<&[View]> = views.chunks(size).collect();
        let mut rest = out;
        let mut copy = |r: &mut Self, frame: &mut Frame<Drr>, k: usize| {
            let pixels = Self::frame_pixels(frame, k)?;
            if pixels.len() > rest.len() {
                return Err(DrrError::NoImage);
            }
            let (slots, tail) = std::mem::take(&mut rest).split_at_mut(pixels.len());
            slots.copy_from_slice(pixels);
            rest = tail;
            r.finish_take(frame);
            Ok(())
        };
        let r = self.render_queued(&batches, &mut copy, &mut |i, (), frame| {
            each(i * size, frame)
        });
        while self.session.finish().is_some() {}
        r
    }

    /// A frame a view, two in flight, each frame's output taken by `take`.
    fn render_one_by_one<T>(
        &mut self,
        views: &[View],
        take: Take<'_, Self, T>,
        each: &mut dyn FnMut(usize, T, Frame<Drr>) -> Result<(), DrrError>,
    ) -> Result<(), DrrError> {
        for v in views {
            self.check_view(v)?;
        }
        let batches: Vec<&[View]> = views.chunks(1).collect();
        let r = self.render_queued(&batches, take, each);
        // Nothing is left queued for a later call, whatever happened.
        while self.session.finish().is_some() {}
        r
    }

    /// The most views one frame renders (see [`Setup::max_batch`]).
    pub fn max_batch(&self) -> usize {
        self.session.subject().batch
    }

    /// Renders `views` (of one detector size) in one frame when they fit
    /// [`Renderer::max_batch`]: each brick marches them all in one launch, so nearby poses (a
    /// registration's population, a training set's augmentations) share the volume's reads and
    /// the frame's fixed costs. More views are rendered in batches of that many. The images
    /// are those of rendering the views one by one, in order.
    pub fn render_batch(&mut self, views: &[View]) -> Result<Vec<Image>, DrrError> {
        let mut out = Vec::with_capacity(views.len());
        self.render_batches(views, |_, images, _| {
            out.extend(images);
            Ok(())
        })?;
        Ok(out)
    }

    /// One batch of at most [`Renderer::max_batch`] views in one frame: the images and the
    /// frame's records.
    pub fn render_batch_frame(
        &mut self,
        views: &[View],
    ) -> Result<(Vec<Image>, Frame<Drr>), DrrError> {
        self.render_batch_frame_with(views, &mut Self::take_images)
    }

    /// As [`Renderer::render_batch_frame`], the frame's output taken by `take`.
    fn render_batch_frame_with<T>(
        &mut self,
        views: &[View],
        take: Take<'_, Self, T>,
    ) -> Result<(T, Frame<Drr>), DrrError> {
        self.check_batch(views)?;
        if views.len() > self.max_batch() {
            return Err(SetupError::Batch(format!(
                "a batch of {} views; this renderer takes at most {} a frame (Setup::max_batch)",
                views.len(),
                self.max_batch()
            ))
            .into());
        }
        let mut frame = self.render_recovering(&ViewBatch {
            views: views.to_vec(),
        })?;
        self.trace.push(&frame);
        if let Some(w) = self.observe(&frame) {
            self.resplit(w)?;
        }
        let out = take(self, &mut frame, views.len())?;
        Ok((out, frame))
    }

    /// Renders `views` in batches of [`Renderer::max_batch`], two frames in flight (as
    /// [`Renderer::render_views`]), and hands each batch's images to `each(index of its first
    /// view, images, frame)`.
    pub fn render_batches(
        &mut self,
        views: &[View],
        mut each: impl FnMut(usize, Vec<Image>, Frame<Drr>) -> Result<(), DrrError>,
    ) -> Result<(), DrrError> {
        self.check_batch(views)?;
        let size = self.max_batch();
        let batches: Vec<&[View]> = views.chunks(size).collect();
        let r = self.render_queued(&batches, &mut Self::take_images, &mut |i, images, frame| {
            each(i * size, images, frame)
        });
        while self.session.finish().is_some() {}
        r
    }

    fn check_batch(&self, views: &[View]) -> Result<(), DrrError> {
        for v in views {
            self.check_view(v)?;
        }
        let sizes = |v: &View| (v.projection.rows, v.projection.cols);
        if views.windows(2).any(|w| sizes(&w[0]) != sizes(&w[1])) {
            return Err(SetupError::Batch(
                "the views of a batch must share one detector size".into(),
            )
            .into());
        }
        Ok(())
    }

    /// Submits a frame of `views`.
    fn submit_views(
        session: &mut Session<B, DrrNode>,
        views: &[View],
    ) -> Result<(), Box<RunError>> {
        session
            .submit(&ViewBatch {
                views: views.to_vec(),
            })
            .map_err(Box::new)
    }

    /// Renders `batches` in order, a frame each, two in flight, and hands each one's images to
    /// `each(batch index, images, frame)`. A frame that fails is rendered again alone, with
    /// the recovery that path has (a lost device is planned out).
    fn render_queued<T>(
        &mut self,
        batches: &[&[View]],
        take: Take<'_, Self, T>,
        each: &mut dyn FnMut(usize, T, Frame<Drr>) -> Result<(), DrrError>,
    ) -> Result<(), DrrError> {
        const IN_FLIGHT: usize = 2;
        // `done` batches are delivered, `next` - `done` are in flight.
        let (mut done, mut next) = (0, 0);
        // Submits batches until `limit` of them have been (one that cannot be recorded stops
        // it there; taking the frames then reaches it and renders it alone).
        let fill = |session: &mut Session<B, DrrNode>, next: &mut usize, limit: usize| {
            while *next < batches.len().min(limit)
                && Self::submit_views(session, batches[*next]).is_ok()
            {
                *next += 1;
            }
        };
        while done < batches.len() {
            fill(&mut self.session, &mut next, done + IN_FLIGHT);
            let mut frame = match (next > done).then(|| self.session.finish()).flatten() {
                Some(Ok(frame)) => frame,
                // A frame that could not be recorded or failed: drop the rest in flight and
                // take this batch alone, where a device fault is recovered from.
                _ => {
                    while self.session.finish().is_some() {}
                    let (out, frame) = self.render_batch_frame_with(batches[done], &mut *take)?;
                    each(done, out, frame)?;
                    done += 1;
                    next = done;
                    continue;
                }
            };
            // The frame has left the session: start the next one before the host takes this
            // one's images, so the devices are not kept waiting for it.
            fill(&mut self.session, &mut next, done + 1 + IN_FLIGHT);
            self.trace.push(&frame);
            let resplit = self.observe(&frame);
            let out = take(self, &mut frame, batches[done].len())?;
            each(done, out, frame)?;
            done += 1;
            if let Some(w) = resplit {
                // The frames in flight march the old bricks: render them again on the new.
                while self.session.finish().is_some() {}
                next = done;
                self.resplit(w)?;
            }
        }
        Ok(())
    }

    fn check_view(&self, view: &View) -> Result<(), DrrError> {
        view.projection.validate()?;
        if view.index_transforms(self.volume()).is_none() {
            return Err(GeometryError::SingularPose.into());
        }
        Ok(())
    }

    /// New weights when the Dynamic policy wants the bricks re-split after `frame`.
    fn observe(&mut self, frame: &Frame<Drr>) -> Option<Vec<f64>> {
        let b = self.balancer.as_mut()?;
        let devices = self.session.plan().devices.clone();
        let w = b.observe(&self.weights, &devices, frame)?;
        let total: f64 = w.iter().sum();
        Some(w.iter().map(|x| x / total).collect())
    }

    /// Plans bricks sized by `weights` and uploads them.
    fn resplit(&mut self, weights: Vec<f64>) -> Result<(), DrrError> {
        let devices = self.session.plan().devices.clone();
        let subject = self.session.subject_arc();
        let exec = self.session.executor().clone();
        let graph = self.session.graph_arc();
        let r = Recovery {
            devices,
            weights,
            failures: Vec::new(),
            warnings: &mut self.warnings,
            cut: None,
        };
        (self.session, self.weights) = Renderer::<B>::open_session(&exec, graph, subject, None, r)?;
        Ok(())
    }

    /// The `views` images of a frame, one after the other in its output, each refused if a
    /// pixel is not finite. The output bytes go back to the session (`frame.output` is left
    /// empty), so the next frame's need not be copied.
    fn take_images(
        &mut self,
        frame: &mut Frame<Drr>,
        views: usize,
    ) -> Result<Vec<Image>, DrrError> {
        let meta = Self::image_meta(frame)?;
        let images = Self::frame_pixels(frame, views)?
            .chunks_exact(meta.rows * meta.cols)
            .map(|data| Image {
                rows: meta.rows,
                cols: meta.cols,
                kind: meta.kind,
                window: meta.window,
                data: data.to_vec(),
            })
            .collect();
        self.finish_take(frame);
        Ok(images)
    }

    fn image_meta(frame: &Frame<Drr>) -> Result<ImageMeta, DrrError> {
        frame
            .output_meta
            .as_deref()
            .and_then(Meta::image)
            .copied()
            .ok_or(DrrError::NoImage)
    }

    /// The pixels of a frame's `views` images, one image after the other, each refused if a
    /// pixel is not finite.
    fn frame_pixels(frame: &Frame<Drr>, views: usize) -> Result<&[f32], DrrError> {
        let meta = Self::image_meta(frame)?;
        let n = meta.rows * meta.cols;
        let all: &[f32] = bytemuck::cast_slice(&frame.output.bytes()[..n * views * 4]);
        if let Some(i) = crate::vocab::guard::first_failing(all, f32::is_finite) {
            // A batch's images lie one after the other: the pixel of its view's image.
            let p = i % n.max(1);
            return Err(DrrError::NonFinitePixel {
                row: p / meta.cols,
                col: p % meta.cols,
                value: all[i],
            });
        }
        Ok(all)
    }

    /// The output bytes go back to the session (`frame.output` is left empty), so the next
    /// frame's need not be allocated.
    fn finish_take(&mut self, frame: &mut Frame<Drr>) {
        self.session.recycle(std::mem::take(&mut frame.output));
        self.last_frame = Some(FrameStats {
            wall_ns: frame.wall_ns,
            commands: frame.records.len(),
        });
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
