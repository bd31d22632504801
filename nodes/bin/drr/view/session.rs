//! The render loop. One thread owns the renderer; each tab has a slot that its newest view
//! request overwrites, and the thread takes, tab by tab in turn, only what is in the slot
//! (latest wins), so a picture never trails the mouse by more than the frame being rendered.
//! Saves queue apart (they are never dropped) and go before the tab's next view.
//!
//! The bricks stay on the devices between frames: the renderer is built once per
//! configuration (ray model and step, exponential, devices, balancing policy, largest
//! detector) and rebuilt only when a request asks for another one; the page is told while it
//! happens.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use drr::engine::backend::sim::SimDevice;
use drr::engine::{Backend, DeviceInfo, Executor, profile};
use drr::geometry::{ConeBeam, Pose};
use drr::{DrrError, Renderer};
use parking_lot::{Condvar, Mutex};
use tokio::sync::{mpsc, watch};

use super::protocol::{
    Busy, DeviceEntry, FrameHeader, ImageFormat, Notice, PartEntry, Request, Share, ViewState,
    encode_frame,
};
use super::{Subject, save};

/// What a tab was last sent: the image (for saving) and the view it shows.
pub struct Shown {
    pub state: ViewState,
    pub cone: ConeBeam,
    pub pose: Pose,
    pub image: drr::Image,
}

pub enum Save {
    Image {
        format: ImageFormat,
        window: Option<[f64; 2]>,
    },
    Scene,
}

struct Tab {
    view: Option<(u64, ViewState)>,
    saves: VecDeque<Save>,
    shown: Option<Arc<Shown>>,
    notices: mpsc::UnboundedSender<String>,
    /// The newest frame not yet sent replaces an older one here too.
    frames: watch::Sender<Option<Bytes>>,
}

#[derive(Default)]
struct Tabs {
    by_id: BTreeMap<u64, Tab>,
    next_id: u64,
    /// The tab served last; the next turn goes to the one after it.
    last_served: u64,
    /// The latest plan and status notices, for tabs that join later.
    plan: Option<String>,
    status: Option<String>,
}

/// The tabs' slots, shared by the server (which fills them) and the render loop.
#[derive(Default)]
pub struct Hub {
    tabs: Mutex<Tabs>,
    wake: Condvar,
}

/// A tab's end of the hub: notices (JSON) and frames to send it.
pub struct Joined {
    pub id: u64,
    pub notices: mpsc::UnboundedReceiver<String>,
    pub frames: watch::Receiver<Option<Bytes>>,
}

enum Work {
    View {
        tab: u64,
        id: u64,
        state: ViewState,
    },
    Save {
        tab: u64,
        save: Save,
        shown: Option<Arc<Shown>>,
    },
}

impl Hub {
    /// A new tab: it is sent `hello(id)`, then the current plan and status.
    pub fn join(&self, hello: impl FnOnce(u64) -> Notice) -> Joined {
        let (notice_tx, notices) = mpsc::unbounded_channel();
        let (frame_tx, frames) = watch::channel(None);
        let mut t = self.tabs.lock();
        t.next_id += 1;
        let id = t.next_id;
        let _ = notice_tx.send(hello(id).to_json());
        for n in t.plan.iter().chain(&t.status) {
            let _ = notice_tx.send(n.clone());
        }
        t.by_id.insert(
            id,
            Tab {
                view: None,
                saves: VecDeque::new(),
                shown: None,
                notices: notice_tx,
                frames: frame_tx,
            },
        );
        Joined {
            id,
            notices,
            frames,
        }
    }

    /// The tab closed: its slot, queue and last image go.
    pub fn leave(&self, tab: u64) {
        self.tabs.lock().by_id.remove(&tab);
    }

    pub fn submit(&self, tab: u64, request: Request) {
        let mut t = self.tabs.lock();
        let Some(slot) = t.by_id.get_mut(&tab) else {
            return;
        };
        match request {
            Request::View { id, state } => slot.view = Some((id, state)),
            Request::SaveImage { format, window } => {
                slot.saves.push_back(Save::Image { format, window })
            }
            Request::SaveScene => slot.saves.push_back(Save::Scene),
        }
        drop(t);
        self.wake.notify_one();
    }

    pub fn notify(&self, tab: u64, notice: &Notice) {
        if let Some(slot) = self.tabs.lock().by_id.get(&tab) {
            let _ = slot.notices.send(notice.to_json());
        }
    }

    /// To every tab; plan and status notices are also kept for tabs that join later.
    pub fn broadcast(&self, notice: &Notice) {
        let json = notice.to_json();
        let mut t = self.tabs.lock();
        match notice {
            Notice::Plan { .. } => t.plan = Some(json.clone()),
            Notice::Status { .. } => t.status = Some(json.clone()),
            _ => {}
        }
        for slot in t.by_id.values() {
            let _ = slot.notices.send(json.clone());
        }
    }

    fn send_frame(&self, tab: u64, frame: Vec<u8>, shown: Shown) {
        if let Some(slot) = self.tabs.lock().by_id.get_mut(&tab) {
            slot.frames.send_replace(Some(Bytes::from(frame)));
            slot.shown = Some(Arc::new(shown));
        }
    }

    /// Waits for work: the next tab after the one served last that has a save queued or a
    /// view in its slot.
    fn next_work(&self) -> Work {
        let mut t = self.tabs.lock();
        loop {
            let after = t.last_served;
            let busy = |(id, tab): (&u64, &Tab)| {
                (tab.view.is_some() || !tab.saves.is_empty()).then_some(*id)
            };
            let pick = t
                .by_id
                .range(after + 1..)
                .find_map(busy)
                .or_else(|| t.by_id.range(..=after).find_map(busy));
            if let Some(tab) = pick {
                t.last_served = tab;
                let slot = t.by_id.get_mut(&tab).expect("picked from the map");
                if let Some(save) = slot.saves.pop_front() {
                    let shown = slot.shown.clone();
                    return Work::Save { tab, save, shown };
                }
                let (id, state) = slot.view.take().expect("picked for its view");
                return Work::View { tab, id, state };
            }
            self.wake.wait(&mut t);
        }
    }
}

/// What the render loop found when it started: the page's device list and first view.
pub struct Ready {
    pub backend: String,
    pub devices: Vec<DeviceEntry>,
    pub initial: ViewState,
}

/// The configuration a renderer is built for: a request that differs in any of these
/// rebuilds it (a smaller detector fits the one built).
#[derive(Clone, Debug, PartialEq)]
struct Config {
    model: drr::brick::Model,
    step_voxels: f32,
    exponential: bool,
    devices: Vec<usize>,
    policy: drr::vocab::Policy,
    max_detector: [usize; 2],
}

impl Config {
    fn serves(&self, s: &ViewState) -> bool {
        self.model == s.model
            && self.step_voxels == s.step_voxels
            && self.exponential == s.exponential
            && self.devices == s.devices
            && self.policy == s.policy
            && s.dim[0] <= self.max_detector[0]
            && s.dim[1] <= self.max_detector[1]
    }

    fn describe(&self, devices: &[DeviceInfo]) -> String {
        let on: Vec<String> = self.devices.iter().map(|&d| devices[d].label()).collect();
        format!(
            "{:?}, step {} voxels, exponential {}, {:?} policy on {}, detector up to {} x {}",
            self.model,
            self.step_voxels,
            if self.exponential { "on" } else { "off" },
            self.policy,
            on.join(", "),
            self.max_detector[0],
            self.max_detector[1]
        )
    }
}

/// Opens the devices (OpenCL, else the CPU reference), builds the first renderer, reports
/// on `ready`, then renders what the tabs ask for until the process ends.
pub fn run(
    subject: Arc<Subject>,
    hub: Arc<Hub>,
    ready: std::sync::mpsc::Sender<Result<Ready, DrrError>>,
) {
    match drr::open_opencl(&|_| true) {
        Ok(exec) => Loop::start(exec, "OpenCL", subject, hub, ready),
        // A mistyped DRR_FAULT is bad input, not a missing OpenCL runtime.
        Err(e @ DrrError::FaultSpec(_)) => {
            let _ = ready.send(Err(e));
        }
        Err(e) => {
            eprintln!(
                "warning: {e}\nwarning: rendering with drr's CPU reference kernels instead (slow)"
            );
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            Loop::start(exec, "CPU reference (no OpenCL)", subject, hub, ready)
        }
    }
}

struct Loop<B: Backend> {
    exec: Executor<B>,
    subject: Arc<Subject>,
    hub: Arc<Hub>,
    current: Option<(Config, Renderer<B>)>,
}

impl<B: Backend> Loop<B> {
    fn start(
        exec: Executor<B>,
        backend: &str,
        subject: Arc<Subject>,
        hub: Arc<Hub>,
        ready: std::sync::mpsc::Sender<Result<Ready, DrrError>>,
    ) {
        let mut lp = Loop {
            exec,
            subject,
            hub,
            current: None,
        };
        let initial = match lp.initial_state() {
            Ok(s) => s,
            Err(e) => {
                let _ = ready.send(Err(e));
                return;
            }
        };
        if let Err(e) = lp.ensure(&initial) {
            let _ = ready.send(Err(e));
            return;
        }
        let devices = lp
            .exec
            .devices()
            .iter()
            .enumerate()
            .map(|(index, d)| DeviceEntry {
                index,
                label: d.label(),
                name: d.name.clone(),
                platform: d.platform.clone(),
            })
            .collect();
        let r = Ready {
            backend: backend.to_string(),
            devices,
            initial,
        };
        if ready.send(Ok(r)).is_err() {
            return;
        }
        lp.serve();
    }

    /// The view the flags (or scene file) describe, with the graph's ray model and policy.
    fn initial_state(&self) -> Result<ViewState, DrrError> {
        let s = &self.subject;
        let all = self.exec.devices();
        let graph = s.graph()?;
        let chosen = match &s.args.devices {
            Some(sel) if sel.0.len() > 1 => {
                return Err(crate::usage(
                    "--devices: per-rank lists (separated by ';') are for mpirun, not drr view",
                ));
            }
            Some(sel) => drr::render::select_devices(all, sel.for_rank(0))
                .map_err(|e| crate::usage(format!("--devices: {e}")))?,
            None => drr::render::select_devices(all, &graph.placement.devices)?,
        };
        let devices = chosen
            .iter()
            .filter_map(|c| all.iter().position(|d| d.id == c.id))
            .collect();
        let (model, step_voxels, policy) = super::graph_choices(&graph);
        let (gantry_deg, tilt_deg) = super::angles_of(&s.base_cone);
        let pose = s.job.pose;
        Ok(ViewState {
            gantry_deg,
            tilt_deg,
            zoom: 1.0,
            pose: [
                pose.rotation_deg[0],
                pose.rotation_deg[1],
                pose.rotation_deg[2],
                pose.translation_mm[0],
                pose.translation_mm[1],
                pose.translation_mm[2],
            ],
            model,
            step_voxels,
            exponential: s.exponential,
            devices,
            policy,
            dim: s.base_cone.dim,
            bits: 16,
        })
    }

    /// Builds the renderer `state` needs unless the current one serves it.
    fn ensure(&mut self, state: &ViewState) -> Result<(), DrrError> {
        if self.current.as_ref().is_some_and(|(c, _)| c.serves(state)) {
            return Ok(());
        }
        let base = self.subject.base_cone.dim;
        let config = Config {
            model: state.model,
            step_voxels: state.step_voxels,
            exponential: state.exponential,
            devices: state.devices.clone(),
            policy: state.policy,
            max_detector: [state.dim[0].max(base[0]), state.dim[1].max(base[1])],
        };
        let all = self.exec.devices().to_vec();
        let what = config.describe(&all);
        self.hub.broadcast(&Notice::Status {
            busy: true,
            message: format!("building the renderer: {what}"),
        });
        // The old bricks go first: a large volume may not fit twice.
        self.current = None;
        let graph = self.subject.graph_for(
            &config.model,
            config.step_voxels,
            config.exponential,
            config.policy,
        )?;
        let devices: Vec<DeviceInfo> = config.devices.iter().map(|&d| all[d].clone()).collect();
        let hub = self.hub.clone();
        let last = Mutex::new(Instant::now());
        let progress = |done: usize, total: usize| {
            let mut t = last.lock();
            if t.elapsed().as_millis() >= 250 || done == total {
                *t = Instant::now();
                hub.broadcast(&Notice::Status {
                    busy: true,
                    message: format!("building the renderer: {what}: setup {done}/{total}"),
                });
            }
        };
        let setup = drr::Setup {
            max_detector: config.max_detector,
            devices: Some(&devices),
            progress: Some(&progress),
            ..drr::Setup::default()
        };
        let built = Renderer::with(
            &self.exec,
            Arc::new(graph),
            self.subject.volume.clone(),
            setup,
        );
        let mut renderer = match built {
            Ok(r) => r,
            Err(e) => {
                self.hub.broadcast(&Notice::Status {
                    busy: false,
                    message: format!("no renderer: {e}"),
                });
                return Err(e);
            }
        };
        warn(&self.hub, &mut renderer);
        let plan = renderer.plan();
        let parts = plan
            .parts
            .iter()
            .map(|p| PartEntry {
                device: plan
                    .device(p.device)
                    .map_or_else(|| format!("device{}", p.device.0), |d| d.label()),
                summary: p.summary.clone(),
            })
            .collect();
        self.hub.broadcast(&Notice::Plan {
            config: what.clone(),
            devices: plan.devices.iter().map(|d| d.label()).collect(),
            weights: renderer.weights().to_vec(),
            parts,
        });
        self.hub.broadcast(&Notice::Status {
            busy: false,
            message: format!("ready: {what}"),
        });
        self.current = Some((config, renderer));
        Ok(())
    }

    fn serve(mut self) -> ! {
        loop {
            let work = self.hub.next_work();
            let tab = match &work {
                Work::View { tab, .. } | Work::Save { tab, .. } => *tab,
            };
            // A bug in a frame must not take the server down: report it, start afresh.
            let done = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.handle(work)));
            let (id, message) = match done {
                Ok(Ok(())) => continue,
                Ok(Err((id, e))) => (id, e.to_string()),
                Err(_) => {
                    self.current = None;
                    let m = "the render loop panicked (a bug); it starts afresh at the next view";
                    (None, m.into())
                }
            };
            self.hub.notify(tab, &Notice::Error { id, message });
        }
    }

    fn handle(&mut self, work: Work) -> Result<(), (Option<u64>, DrrError)> {
        match work {
            Work::View { tab, id, state } => self.render(tab, id, state).map_err(|e| (Some(id), e)),
            Work::Save { tab, save, shown } => {
                let shown = shown.ok_or_else(|| {
                    (
                        None,
                        DrrError::usage("nothing to save yet: no frame was shown"),
                    )
                })?;
                let (path, what) =
                    save::save(&self.subject, &save, &shown).map_err(|e| (None, e))?;
                self.hub.notify(
                    tab,
                    &Notice::Saved {
                        path: path.display().to_string(),
                        what,
                    },
                );
                Ok(())
            }
        }
    }

    fn render(&mut self, tab: u64, id: u64, state: ViewState) -> Result<(), DrrError> {
        let started = Instant::now();
        self.ensure(&state)?;
        let cone = super::cone_for(&self.subject.base_cone, &state);
        cone.validate()?;
        let pose = Pose {
            rotation_deg: [state.pose[0], state.pose[1], state.pose[2]],
            translation_mm: [state.pose[3], state.pose[4], state.pose[5]],
            centre_mm: self.subject.job.pose.centre_mm,
        };
        let view = drr::vocab::View {
            projection: cone.projection(),
            world_from_volume: pose.world_from_volume(self.subject.volume.centre_mm()),
        };
        let (_, renderer) = self.current.as_mut().expect("ensured above");
        let result = renderer.render_view_frame(&view);
        let (image, frame) = match result {
            Ok(r) => r,
            Err(e) => {
                // A failure on the devices leaves the renderer in doubt: build it afresh.
                if !e.is_bad_input() {
                    self.current = None;
                }
                return Err(e);
            }
        };
        let prof = profile(renderer.plan(), &[(&frame).into()]);
        warn(&self.hub, renderer);
        let header = FrameHeader {
            id,
            rows: image.rows,
            cols: image.cols,
            bits: state.bits,
            range: [image.min(), image.max()],
            frame_ms: frame.wall_ns as f64 / 1e6,
            render_ms: 0.0,
            gantry_deg: state.gantry_deg,
            tilt_deg: state.tilt_deg,
            zoom: state.zoom,
            shares: prof
                .rows
                .iter()
                .map(|r| Share {
                    device: r.device.clone(),
                    node: r.node.clone(),
                    ms: r.time_ns as f64 / 1e6,
                    share: r.share,
                })
                .collect(),
            busy: prof
                .devices
                .iter()
                .map(|d| Busy {
                    device: d.device.clone(),
                    busy_ms: d.busy_ns as f64 / 1e6,
                })
                .collect(),
        };
        let header = FrameHeader {
            render_ms: started.elapsed().as_secs_f64() * 1e3,
            ..header
        };
        let bytes = encode_frame(&header, &image.data);
        self.hub.send_frame(
            tab,
            bytes,
            Shown {
                state,
                cone,
                pose,
                image,
            },
        );
        Ok(())
    }
}

/// What the renderer worked around (a device out of memory, lost...), to every tab.
fn warn<B: Backend>(hub: &Hub, renderer: &mut Renderer<B>) {
    for w in renderer.take_warnings() {
        hub.broadcast(&Notice::Warning {
            message: w.to_string(),
        });
    }
}
