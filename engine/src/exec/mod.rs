//! The executor: a long-lived set of worker threads, one per device plus one for the host
//! (after Taskflow's executor). Each run hands every worker its commands in schedule order; a
//! worker enqueues a command once its dependencies are enqueued (same context: their events go
//! in the wait list) or completed (host or another context: it blocks). A failed command
//! cancels its successors and the error names the instance and device.

use std::any::Any;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{Receiver, Sender, unbounded};
use parking_lot::{Condvar, Mutex};
use serde::Serialize;

use crate::backend::{Backend, BackendError, DeviceArg, DeviceOp, DeviceTiming};
use crate::command::{Command, Op};
use crate::device::{DeviceId, DeviceInfo, Placement, Queue};
use crate::graph::Graph;
use crate::kernel::{Arg, CpuArg};
use crate::mem::{HostBuf, MemDesc, ResourceId};
use crate::node::{Node, NodeError};
use crate::plan::{Plan, Scene};
use crate::record::{AfterFrameCtx, AfterSetupCtx, Meta, Pass, record};
use crate::schedule::{Schedule, ScheduleError, Wait, schedule};

#[derive(Clone, Debug, thiserror::Error)]
pub enum RunError {
    #[error("{label} on {device}: {source}")]
    Device {
        label: String,
        device: String,
        source: BackendError,
    },
    #[error("{label} on host: {message}")]
    Host { label: String, message: String },
    #[error("{label} cancelled because {cause} failed")]
    Cancelled { label: String, cause: String },
    #[error("allocating {label} on {device}: {source}")]
    Alloc {
        label: String,
        device: String,
        source: BackendError,
    },
    #[error("recording {label}: {source}")]
    Record { label: String, source: NodeError },
    /// A node's check of what the frame produced failed (see [`Node::after_frame`]).
    #[error("{label} on {device}: {message}")]
    Check {
        label: String,
        device: String,
        message: String,
    },
    #[error(transparent)]
    Schedule(#[from] ScheduleError),
}

impl RunError {
    /// The failure behind a chain of cancellations.
    pub fn is_cancellation(&self) -> bool {
        matches!(self, RunError::Cancelled { .. })
    }
    pub fn backend_error(&self) -> Option<&BackendError> {
        match self {
            RunError::Device { source, .. } | RunError::Alloc { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// What happened to one command: for traces and profiles.
#[derive(Clone, Debug, Serialize)]
pub struct CommandRecord {
    pub step: usize,
    pub label: String,
    pub instance: usize,
    pub queue: Queue,
    pub what: String,
    pub bytes: usize,
    pub waits: Vec<Wait>,
    /// Host clock, ns since the executor started: when the command was handed to its queue
    /// (host commands: when they started) and when it was seen complete.
    pub host_enqueue_ns: u64,
    pub host_done_ns: u64,
    /// Device clock (OpenCL profiling or the simulated clock); None for host commands.
    pub device: Option<DeviceTiming>,
}

enum Backing<B: Backend> {
    Host(Mutex<HostBuf>),
    Device(B::Mem, MemDesc),
    /// Freed after setup: only setup read it.
    Released,
}

/// Every resource of a session: the plan's, then the second copies of what frames write (for
/// a frame in flight beside another, see [`Session::submit`]), ids running on past the plan's.
struct Memory<B: Backend> {
    plan: Arc<Vec<Backing<B>>>,
    twins: Option<Arc<Vec<Backing<B>>>>,
}

impl<B: Backend> Clone for Memory<B> {
    fn clone(&self) -> Self {
        Memory {
            plan: self.plan.clone(),
            twins: self.twins.clone(),
        }
    }
}

impl<B: Backend> std::ops::Index<usize> for Memory<B> {
    type Output = Backing<B>;
    fn index(&self, i: usize) -> &Backing<B> {
        match self.plan.get(i) {
            Some(b) => b,
            None => {
                &self.twins.as_ref().expect("a twin resource without twins")[i - self.plan.len()]
            }
        }
    }
}

enum Slot<E> {
    Pending,
    Submitted {
        event: E,
        at_ns: u64,
    },
    Done {
        event: Option<E>,
        at_ns: u64,
        done_ns: u64,
    },
    Failed(RunError),
}

struct Job<B: Backend> {
    backend: Arc<B>,
    commands: Vec<Command>,
    schedule: Schedule,
    mems: Memory<B>,
    slots: Mutex<Vec<Slot<B::Event>>>,
    changed: Condvar,
    epoch: Instant,
    device_labels: Vec<String>,
}

impl<B: Backend> Job<B> {
    fn now(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }

    fn set(&self, i: usize, s: Slot<B::Event>) {
        self.slots.lock()[i] = s;
        self.changed.notify_all();
    }

    fn cancel(&self, i: usize, cause: &RunError) -> RunError {
        let root = match cause {
            RunError::Cancelled { cause, .. } => cause.clone(),
            _ => self.commands_label_of_failure(cause),
        };
        let e = RunError::Cancelled {
            label: self.commands[i].label.clone(),
            cause: root,
        };
        self.set(i, Slot::Failed(e.clone()));
        e
    }

    fn commands_label_of_failure(&self, e: &RunError) -> String {
        match e {
            RunError::Device { label, device, .. } => format!("{label} on {device}"),
            RunError::Host { label, .. } => format!("{label} on host"),
            other => other.to_string(),
        }
    }

    /// Step `j`'s event once it is enqueued (None for host steps, which are then done).
    fn submitted(&self, j: usize) -> Result<Option<B::Event>, RunError> {
        let mut slots = self.slots.lock();
        loop {
            match &slots[j] {
                Slot::Pending => self.changed.wait(&mut slots),
                Slot::Submitted { event, .. } => return Ok(Some(event.clone())),
                Slot::Done { event, .. } => return Ok(event.clone()),
                Slot::Failed(e) => return Err(e.clone()),
            }
        }
    }

    /// Blocks until step `j` has completed.
    fn complete(&self, j: usize) -> Result<(), RunError> {
        let (event, at_ns) = {
            let mut slots = self.slots.lock();
            loop {
                match &slots[j] {
                    Slot::Pending => self.changed.wait(&mut slots),
                    Slot::Submitted { event, at_ns } => break (event.clone(), *at_ns),
                    Slot::Done { .. } => return Ok(()),
                    Slot::Failed(e) => return Err(e.clone()),
                }
            }
        };
        let result = self.backend.wait(std::slice::from_ref(&event));
        let mut slots = self.slots.lock();
        let out = match result {
            Ok(()) => {
                if matches!(slots[j], Slot::Submitted { .. }) {
                    slots[j] = Slot::Done {
                        event: Some(event),
                        at_ns,
                        done_ns: self.now(),
                    };
                }
                Ok(())
            }
            Err(source) => {
                let e = self.device_error(j, source);
                slots[j] = Slot::Failed(e.clone());
                Err(e)
            }
        };
        self.changed.notify_all();
        out
    }

    fn device_error(&self, j: usize, source: BackendError) -> RunError {
        let device = match self.schedule.steps[j].queue {
            Queue::Device(d, _) => self.device_labels[d.0].clone(),
            Queue::Host => "host".into(),
        };
        RunError::Device {
            label: self.commands[j].label.clone(),
            device,
            source,
        }
    }

    fn device_mem(&self, r: ResourceId) -> Result<(&B::Mem, MemDesc), String> {
        match &self.mems[r.0] {
            Backing::Device(m, d) => Ok((m, *d)),
            Backing::Host(_) => Err(format!("resource {r:?} is on the host")),
            Backing::Released => Err(format!("resource {r:?} was freed after setup")),
        }
    }

    fn run_device_step(&self, i: usize, device: DeviceId, lane: crate::device::Lane) {
        let step = &self.schedule.steps[i];
        let mut events = Vec::new();
        for w in &step.waits {
            let r = match *w {
                Wait::Event(j) => self.submitted(j).map(|e| events.extend(e)),
                Wait::Host(j) => self.complete(j),
            };
            if let Err(cause) = r {
                self.cancel(i, &cause);
                return;
            }
        }
        let cmd = &self.commands[i];
        let at_ns = self.now();
        let result = (|| -> Result<B::Event, BackendError> {
            let bad = |m: String| BackendError::Other(m);
            let op = match &cmd.op {
                Op::Upload { dst, data } => {
                    let (m, desc) = self.device_mem(*dst).map_err(bad)?;
                    DeviceOp::Upload {
                        dst: m,
                        dst_desc: desc,
                        src: data.as_slice().as_ptr(),
                        len: data.len(),
                    }
                }
                Op::Copy { src, dst, bytes } => match (&self.mems[src.0], &self.mems[dst.0]) {
                    (Backing::Device(s, _), Backing::Host(h)) => {
                        // The host buffer never reallocates; nothing touches it until this
                        // download completes (the schedule orders every other access after it).
                        let ptr = h.lock().bytes_mut().as_mut_ptr();
                        DeviceOp::Download {
                            src: s,
                            dst: ptr,
                            len: *bytes,
                        }
                    }
                    (Backing::Host(h), Backing::Device(t, td)) => {
                        let ptr = h.lock().bytes().as_ptr();
                        DeviceOp::Upload {
                            dst: t,
                            dst_desc: *td,
                            src: ptr,
                            len: *bytes,
                        }
                    }
                    (Backing::Device(s, sd), Backing::Device(t, td)) => DeviceOp::Copy {
                        src: s,
                        src_desc: *sd,
                        dst: t,
                        dst_desc: *td,
                        bytes: *bytes,
                    },
                    (Backing::Host(_), Backing::Host(_)) => {
                        return Err(bad("host-to-host copy on a device queue".into()));
                    }
                    _ => return Err(bad("copy of a resource freed after setup".into())),
                },
                Op::Launch(l) => {
                    let mut args = Vec::with_capacity(l.args.len());
                    for a in &l.args {
                        args.push(match a {
                            Arg::Read(r) | Arg::Write(r) | Arg::ReadWrite(r) => {
                                let (m, d) = self.device_mem(*r).map_err(bad)?;
                                DeviceArg::Mem(m, d)
                            }
                            Arg::U32(v) => DeviceArg::U32(*v),
                            Arg::I32(v) => DeviceArg::I32(*v),
                            Arg::F32(v) => DeviceArg::F32(*v),
                            Arg::F32x4(v) => DeviceArg::F32x4(*v),
                            Arg::I32x4(v) => DeviceArg::I32x4(*v),
                        });
                    }
                    DeviceOp::Launch {
                        kernel: l.kernel,
                        defines: &l.defines,
                        args,
                        global: l.global,
                        local: l.local,
                    }
                }
            };
            // SAFETY: host memory referenced by `op` (the job's command data and host buffers)
            // lives in this job, which is kept until every submitted command has completed.
            let ev = unsafe { self.backend.enqueue(device, lane, op, &events)? };
            if step.flush {
                self.backend.flush(device, lane)?;
            }
            Ok(ev)
        })();
        match result {
            Ok(event) => self.set(i, Slot::Submitted { event, at_ns }),
            Err(source) => {
                let e = self.device_error(i, source);
                self.set(i, Slot::Failed(e));
            }
        }
    }

    fn run_host_step(&self, i: usize) {
        let step = &self.schedule.steps[i];
        for w in &step.waits {
            if let Err(cause) = self.complete(w.step()) {
                self.cancel(i, &cause);
                return;
            }
        }
        let cmd = &self.commands[i];
        let at_ns = self.now();
        let host = |r: &ResourceId| match &self.mems[r.0] {
            Backing::Host(h) => Ok(h),
            Backing::Device(..) => Err(format!("resource {r:?} is on a device")),
            Backing::Released => Err(format!("resource {r:?} was freed after setup")),
        };
        let result = (|| -> Result<(), String> {
            match &cmd.op {
                Op::Upload { dst, data } => {
                    let mut g = host(dst)?.lock();
                    let n = data.len().min(g.len());
                    g.bytes_mut()[..n].copy_from_slice(&data.as_slice()[..n]);
                }
                Op::Copy { src, dst, bytes } => {
                    if src == dst {
                        return Err("copy onto itself".into());
                    }
                    let s = host(src)?.lock();
                    let mut t = host(dst)?.lock();
                    let n = (*bytes).min(s.len()).min(t.len());
                    t.bytes_mut()[..n].copy_from_slice(&s.bytes()[..n]);
                }
                Op::Launch(l) => {
                    let mut ids: Vec<ResourceId> = Vec::new();
                    for a in &l.args {
                        if let Some(r) = a.resource() {
                            if ids.contains(&r) {
                                return Err(format!(
                                    "{}: the same buffer is passed twice",
                                    l.kernel.entry
                                ));
                            }
                            ids.push(r);
                        }
                    }
                    let mut guards = ids
                        .iter()
                        .map(|r| host(r).map(|h| h.lock()))
                        .collect::<Result<Vec<_>, _>>()?;
                    // Host resources are plain buffers; their sizes, read before borrowing.
                    let sizes: Vec<usize> = guards.iter().map(|g| g.len()).collect();
                    let mut slices: Vec<Option<&mut [u8]>> =
                        guards.iter_mut().map(|g| Some(g.bytes_mut())).collect();
                    let mut k = 0;
                    let args = l
                        .args
                        .iter()
                        .map(|a| match a {
                            Arg::Read(_) | Arg::Write(_) | Arg::ReadWrite(_) => {
                                k += 1;
                                CpuArg::Mem {
                                    desc: MemDesc::Buffer {
                                        bytes: sizes[k - 1],
                                    },
                                    bytes: slices[k - 1].take(),
                                }
                            }
                            Arg::U32(v) => CpuArg::U32(*v),
                            Arg::I32(v) => CpuArg::I32(*v),
                            Arg::F32(v) => CpuArg::F32(*v),
                            Arg::F32x4(v) => CpuArg::F32x4(*v),
                            Arg::I32x4(v) => CpuArg::I32x4(*v),
                        })
                        .collect();
                    crate::backend::run_cpu_kernel(l.kernel, &l.defines, l.global, args)?;
                }
            }
            Ok(())
        })();
        match result {
            Ok(()) => self.set(
                i,
                Slot::Done {
                    event: None,
                    at_ns,
                    done_ns: self.now(),
                },
            ),
            Err(message) => self.set(
                i,
                Slot::Failed(RunError::Host {
                    label: cmd.label.clone(),
                    message,
                }),
            ),
        }
    }
}

trait Runnable: Send + Sync {
    fn run_step(&self, i: usize);
}

impl<B: Backend> Runnable for Job<B> {
    fn run_step(&self, i: usize) {
        match self.schedule.steps[i].queue {
            Queue::Host => self.run_host_step(i),
            Queue::Device(d, lane) => self.run_device_step(i, d, lane),
        }
    }
}

struct Work {
    job: Arc<dyn Runnable>,
    steps: Vec<usize>,
}

fn worker(rx: Receiver<Work>) {
    for w in rx {
        for &i in &w.steps {
            w.job.run_step(i);
        }
    }
}

struct Inner<B: Backend> {
    backend: Arc<B>,
    device_tx: Vec<Sender<Work>>,
    host_tx: Option<Sender<Work>>,
    threads: Vec<JoinHandle<()>>,
    epoch: Instant,
}

impl<B: Backend> Drop for Inner<B> {
    fn drop(&mut self) {
        // Closing the channels ends the workers.
        self.device_tx.clear();
        self.host_tx = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Worker threads over a backend; cheap to clone, shut down when the last clone drops.
pub struct Executor<B: Backend> {
    inner: Arc<Inner<B>>,
}

impl<B: Backend> Clone for Executor<B> {
    fn clone(&self) -> Self {
        Executor {
            inner: self.inner.clone(),
        }
    }
}

impl<B: Backend> Executor<B> {
    pub fn new(backend: B) -> Executor<B> {
        let backend = Arc::new(backend);
        let mut threads = Vec::new();
        let mut spawn = |name: String| {
            let (tx, rx) = unbounded::<Work>();
            threads.push(
                std::thread::Builder::new()
                    .name(name)
                    .spawn(move || worker(rx))
                    .expect("spawning a worker thread"),
            );
            tx
        };
        let device_tx = backend
            .devices()
            .iter()
            .map(|d| spawn(format!("drr-{}", d.label())))
            .collect();
        let host_tx = Some(spawn("drr-host".into()));
        Executor {
            inner: Arc::new(Inner {
                backend,
                device_tx,
                host_tx,
                threads,
                epoch: Instant::now(),
            }),
        }
    }

    pub fn backend(&self) -> &B {
        &self.inner.backend
    }

    pub fn devices(&self) -> &[DeviceInfo] {
        self.inner.backend.devices()
    }

    /// Nanoseconds since the executor started, the host clock of [`CommandRecord`]s.
    pub fn now_ns(&self) -> u64 {
        self.inner.epoch.elapsed().as_nanos() as u64
    }

    /// Schedules and runs `commands` to completion, calling `progress(done, total)` as they
    /// complete (in order).
    fn run(
        &self,
        plan: &Plan,
        mems: &Arc<Vec<Backing<B>>>,
        commands: Vec<Command>,
        progress: &dyn Fn(usize, usize),
    ) -> Result<Vec<CommandRecord>, RunError> {
        let mems = Memory {
            plan: mems.clone(),
            twins: None,
        };
        let home = |r: ResourceId| plan.placement_of(r);
        self.submit(plan, &home, mems, commands)?.wait(progress)
    }

    /// Schedules `commands` and hands them to the workers; [`Running::wait`] collects them.
    /// `home` says where each resource lives (the plan's and any twins).
    fn submit(
        &self,
        plan: &Plan,
        home: &dyn Fn(ResourceId) -> Placement,
        mems: Memory<B>,
        commands: Vec<Command>,
    ) -> Result<Running<B>, RunError> {
        let ctx = |d: DeviceId| {
            plan.device(d)
                .map_or(crate::device::ContextId(usize::MAX), |i| i.context)
        };
        let schedule = schedule(&commands, home, &ctx)?;
        debug_assert_eq!(schedule.verify(&commands), Ok(()));
        let n = commands.len();
        let device_labels = self.devices().iter().map(|d| d.label()).collect();
        let job = Arc::new(Job {
            backend: self.inner.backend.clone(),
            commands,
            schedule,
            mems,
            slots: Mutex::new((0..n).map(|_| Slot::Pending).collect()),
            changed: Condvar::new(),
            epoch: self.inner.epoch,
            device_labels,
        });
        let n_dev = self.inner.device_tx.len();
        let mut per_worker: Vec<Vec<usize>> = vec![Vec::new(); n_dev + 1];
        for (i, s) in job.schedule.steps.iter().enumerate() {
            let w = match s.queue {
                Queue::Host => n_dev,
                Queue::Device(d, _) => d.0,
            };
            per_worker[w].push(i);
        }
        for (w, steps) in per_worker.into_iter().enumerate() {
            if steps.is_empty() {
                continue;
            }
            let tx = if w == n_dev {
                self.inner.host_tx.as_ref().expect("host worker")
            } else {
                &self.inner.device_tx[w]
            };
            tx.send(Work {
                job: job.clone(),
                steps,
            })
            .expect("worker thread alive");
        }
        Ok(Running { job, waited: false })
    }
}

/// A job handed to the workers. Dropping it waits for every command, as they may still use
/// its memory.
struct Running<B: Backend> {
    job: Arc<Job<B>>,
    waited: bool,
}

impl<B: Backend> Running<B> {
    /// Blocks until every command has completed and returns their records, or the first
    /// failure (a root cause before the cancellations it caused).
    fn wait(mut self, progress: &dyn Fn(usize, usize)) -> Result<Vec<CommandRecord>, RunError> {
        let job = self.job.clone();
        let n = job.commands.len();
        let mut first_error: Option<RunError> = None;
        for i in 0..n {
            let r = job.complete(i);
            progress(i + 1, n);
            if let Err(e) = r {
                match &first_error {
                    None => first_error = Some(e),
                    Some(prev) if prev.is_cancellation() && !e.is_cancellation() => {
                        first_error = Some(e)
                    }
                    _ => {}
                }
            }
        }
        self.waited = true;
        if let Some(e) = first_error {
            drop(job);
            self.release();
            return Err(e);
        }
        let slots = job.slots.lock();
        let records = (0..n)
            .map(|i| {
                let cmd = &job.commands[i];
                let step = &job.schedule.steps[i];
                let (event, at_ns, done_ns) = match &slots[i] {
                    Slot::Done {
                        event,
                        at_ns,
                        done_ns,
                    } => (event.as_ref(), *at_ns, *done_ns),
                    _ => (None, 0, 0),
                };
                CommandRecord {
                    step: i,
                    label: cmd.label.clone(),
                    instance: cmd.instance,
                    queue: step.queue,
                    what: cmd.what(),
                    bytes: cmd.bytes_moved(),
                    waits: step.waits.clone(),
                    host_enqueue_ns: at_ns,
                    host_done_ns: done_ns,
                    device: event.and_then(|e| job.backend.timing(e)),
                }
            })
            .collect();
        drop(slots);
        drop(job);
        self.release();
        Ok(records)
    }

    /// Waits, briefly, for the workers to let go of the job once its commands are done, so
    /// that its memory is freed when the frame is taken and not a moment later on a worker
    /// thread (a session dropped and made again at once would find it still held).
    fn release(&self) {
        let deadline = Instant::now() + std::time::Duration::from_millis(100);
        while Arc::strong_count(&self.job) > 1 && Instant::now() < deadline {
            std::thread::yield_now();
        }
    }
}

impl<B: Backend> Drop for Running<B> {
    fn drop(&mut self) {
        if !self.waited {
            for i in 0..self.job.commands.len() {
                let _ = self.job.complete(i);
            }
            self.release();
        }
    }
}

/// One rendered frame: the output bytes and what every command did.
pub struct Frame {
    pub output: HostBuf,
    /// Metadata the producer attached to the output (for a DRR, its shape).
    pub output_meta: Option<Arc<dyn Any + Send + Sync>>,
    pub records: Vec<CommandRecord>,
    /// Host wall time from the start of recording to the output being ready.
    pub wall_ns: u64,
    pub started_ns: u64,
    /// Ran beside the frame submitted before it, on second copies of what frames write (see
    /// [`Session::submit`]).
    pub overlapped: bool,
}

/// A graph planned on devices with its scene loaded: resources allocated and setup done, so
/// frames only run the per-frame commands (the paper's render slot).
pub struct Session<B: Backend, N: Node> {
    exec: Executor<B>,
    graph: Arc<Graph<N>>,
    plan: Arc<Plan>,
    mems: Arc<Vec<Backing<B>>>,
    scene: Arc<Scene>,
    setup_meta: Meta,
    pub setup_records: Vec<CommandRecord>,
    pub setup_wall_ns: u64,
    twins: Twins<B>,
    /// Frames submitted and not yet taken, oldest first.
    flights: VecDeque<Flight<B>>,
    /// Output buffers handed back (see [`Session::recycle`]), swapped in for a frame's output
    /// instead of copying it out.
    spare: Mutex<Vec<HostBuf>>,
}

/// Second copies of the resources frames write, so that a frame can run while the one before
/// it is still downloading, compositing or being checked. Made when first needed.
enum Twins<B: Backend> {
    Untried,
    Ready {
        mems: Arc<Vec<Backing<B>>>,
        /// Plan resource -> its twin's id (past the plan's ids).
        of: HashMap<ResourceId, ResourceId>,
        /// Twin (id minus the plan's count) -> the plan resource it copies.
        origin: Vec<ResourceId>,
    },
    /// Frames run one at a time (why, for [`Session::overlap`]).
    Unavailable(String),
}

/// Above this many bytes of twins on one device (or the host) frames do not overlap.
const TWIN_BUDGET_BYTES: u64 = 256 << 20;

/// The resources a frame's commands touch: what they write, and whether each one's first
/// access writes it whole (so the frame does not read what an earlier frame left there).
#[derive(Default)]
struct Footprint {
    touched: HashSet<ResourceId>,
    written: HashSet<ResourceId>,
    first_written: HashSet<ResourceId>,
}

impl Footprint {
    fn writes_first(&self, r: ResourceId) -> bool {
        self.first_written.contains(&r)
    }

    fn of(commands: &[Command]) -> Footprint {
        let mut f = Footprint::default();
        for c in commands {
            for (r, acc) in c.accesses() {
                if f.touched.insert(r) && acc == crate::command::Access::Write {
                    f.first_written.insert(r);
                }
                if acc != crate::command::Access::Read {
                    f.written.insert(r);
                }
            }
        }
        f
    }
}

struct Flight<B: Backend> {
    /// 0: the plan's resources; 1: their twins.
    slot: usize,
    beside: bool,
    footprint: Footprint,
    state: FlightState<B>,
}

enum FlightState<B: Backend> {
    Running {
        run: Running<B>,
        meta: Meta,
        started_ns: u64,
        t0: Instant,
    },
    Done(Result<Frame, RunError>),
}

impl<B: Backend, N: Node> Session<B, N> {
    pub fn new(
        exec: &Executor<B>,
        graph: Arc<Graph<N>>,
        plan: Plan,
        scene: Arc<Scene>,
    ) -> Result<Self, RunError> {
        Session::with_progress(exec, graph, plan, scene, &|_, _| {})
    }

    /// As [`Session::new`], reporting setup commands (uploads, pre-filters) as they complete.
    pub fn with_progress(
        exec: &Executor<B>,
        graph: Arc<Graph<N>>,
        plan: Plan,
        scene: Arc<Scene>,
        progress: &dyn Fn(usize, usize),
    ) -> Result<Self, RunError> {
        let t0 = Instant::now();
        let mut mems = Vec::with_capacity(plan.resources.len());
        for r in &plan.resources {
            mems.push(match r.placement {
                Placement::Host => Backing::Host(Mutex::new(HostBuf::zeroed(r.desc.bytes()))),
                Placement::Device(d) => {
                    let m = exec
                        .backend()
                        .alloc(d, &r.desc, &r.label)
                        .map_err(|source| RunError::Alloc {
                            label: r.label.clone(),
                            device: plan.device(d).map_or("?".into(), |i| i.label()),
                            source,
                        })?;
                    Backing::Device(m, r.desc)
                }
            });
        }
        let mut mems = Arc::new(mems);
        let none: &Scene = &();
        let (mut setup_meta, setup_records) = if plan.stream_slots.is_some() {
            // Streamed parts are set up inside every frame.
            (Meta::default(), Vec::new())
        } else {
            let (commands, meta) =
                record(&graph, &plan, Pass::Setup, &*scene, none, &Meta::default())
                    .map_err(|(label, source)| RunError::Record { label, source })?;
            (meta, exec.run(&plan, &mems, commands, progress)?)
        };
        if plan.stream_slots.is_none() {
            // What setup found, read back on the host.
            let read = |r: ResourceId| match &mems[r.0] {
                Backing::Host(h) => Some(h.lock().bytes().to_vec()),
                _ => None,
            };
            for (i, inst) in plan.instances.iter().enumerate() {
                if let Some(n) = inst.node_index() {
                    let mut ctx = AfterSetupCtx {
                        plan: &plan,
                        instance: i,
                        read: &read,
                        meta: &mut setup_meta,
                    };
                    graph.node(n).node.after_setup(&mut ctx).map_err(|source| {
                        RunError::Record {
                            label: inst.label.clone(),
                            source,
                        }
                    })?;
                }
            }
            // Free what only setup needed (the job that used it is gone, so nobody else holds it).
            if let Some(m) = Arc::get_mut(&mut mems) {
                for r in &plan.setup_only {
                    m[r.0] = Backing::Released;
                }
            }
        }
        Ok(Session {
            exec: exec.clone(),
            graph,
            plan: Arc::new(plan),
            mems,
            scene,
            setup_meta,
            setup_records,
            setup_wall_ns: t0.elapsed().as_nanos() as u64,
            twins: Twins::Untried,
            flights: VecDeque::new(),
            spare: Mutex::new(Vec::new()),
        })
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The scene the session was loaded with.
    pub fn scene(&self) -> &Scene {
        &*self.scene
    }

    pub fn scene_arc(&self) -> Arc<Scene> {
        self.scene.clone()
    }

    pub fn graph_arc(&self) -> Arc<Graph<N>> {
        self.graph.clone()
    }

    pub fn graph(&self) -> &Graph<N> {
        &self.graph
    }

    pub fn executor(&self) -> &Executor<B> {
        &self.exec
    }

    /// Records, schedules and runs one frame for `view`, and returns the output. Frames
    /// submitted before it and not yet taken stay queued for [`Session::finish`].
    pub fn render(&mut self, view: &Scene) -> Result<Frame, RunError> {
        self.submit(view)?;
        let flight = self.flights.pop_back().expect("the frame just submitted");
        self.settle(flight)
    }

    /// Records one frame for `view` and starts it; [`Session::finish`] takes the frames in
    /// the order they were submitted. A frame runs beside the one before it (on second copies
    /// of what frames write) when neither touches what the other writes and it reads nothing
    /// an earlier frame left behind; otherwise it waits for the earlier one. So a sweep keeps
    /// the devices marching while the host downloads, composites and checks the last view.
    pub fn submit(&mut self, view: &Scene) -> Result<(), RunError> {
        let started_ns = self.exec.now_ns();
        let t0 = Instant::now();
        let pass = if self.plan.stream_slots.is_some() {
            Pass::Streamed
        } else {
            Pass::Frame
        };
        let (mut commands, meta) = record(
            &self.graph,
            &self.plan,
            pass,
            &*self.scene,
            view,
            &self.setup_meta,
        )
        .map_err(|(label, source)| RunError::Record { label, source })?;
        let footprint = Footprint::of(&commands);
        let running: Vec<usize> = (0..self.flights.len())
            .filter(|&i| matches!(self.flights[i].state, FlightState::Running { .. }))
            .collect();
        // The slot the latest running frame does not hold, if this frame may run beside every
        // running frame; else slot 0 once they are done.
        let (slot, beside) = match running.last() {
            Some(&last) if self.may_overlap(&footprint, &running) => {
                (1 - self.flights[last].slot, true)
            }
            _ => (0, false),
        };
        for i in running {
            if !beside || self.flights[i].slot == slot {
                self.settle_at(i);
            }
        }
        let mems = Memory {
            plan: self.mems.clone(),
            twins: match &self.twins {
                Twins::Ready { mems, .. } => Some(mems.clone()),
                _ => None,
            },
        };
        let plan = &self.plan;
        let home = |r: ResourceId| match plan.resources.get(r.0) {
            Some(d) => d.placement,
            None => match &self.twins {
                Twins::Ready { origin, .. } => {
                    plan.resources[origin[r.0 - plan.resources.len()].0].placement
                }
                _ => Placement::Host,
            },
        };
        if slot == 1 {
            let Twins::Ready { of, .. } = &self.twins else {
                unreachable!("slot 1 is only chosen with twins");
            };
            for c in &mut commands {
                c.map_resources(&|r| of.get(&r).copied().unwrap_or(r));
            }
        }
        let run = self.exec.submit(plan, &home, mems, commands)?;
        self.flights.push_back(Flight {
            slot,
            beside,
            footprint,
            state: FlightState::Running {
                run,
                meta,
                started_ns,
                t0,
            },
        });
        Ok(())
    }

    /// The oldest submitted frame, once it is done (None when none is queued).
    pub fn finish(&mut self) -> Option<Result<Frame, RunError>> {
        let flight = self.flights.pop_front()?;
        Some(self.settle(flight))
    }

    /// Hands back a frame's output bytes once read, so that a later frame's output moves into
    /// its [`Frame`] instead of being copied there.
    pub fn recycle(&self, output: HostBuf) {
        let mut spare = self.spare.lock();
        if spare.len() < 2 && !output.is_empty() {
            spare.push(output);
        }
    }

    /// Frames submitted and not yet taken.
    pub fn in_flight(&self) -> usize {
        self.flights.len()
    }

    /// Why frames of this session do not overlap, if they do not (None while they may, or
    /// before a second frame has been submitted beside a first).
    pub fn overlap(&self) -> Option<&str> {
        match &self.twins {
            Twins::Unavailable(why) => Some(why),
            _ => None,
        }
    }

    /// Whether a frame of `footprint` may run beside the `running` frames: every resource one
    /// writes and the other touches has twins, and the new frame writes each twinned resource
    /// it touches before reading it. The first such frame makes the twins.
    fn may_overlap(&mut self, footprint: &Footprint, running: &[usize]) -> bool {
        if self.plan.stream_slots.is_some() {
            self.twins = Twins::Unavailable(
                "the bricks are streamed: each frame uploads them into shared slots".into(),
            );
            return false;
        }
        if matches!(self.twins, Twins::Untried) {
            self.twins = self.make_twins(footprint);
        }
        let Twins::Ready { of, .. } = &self.twins else {
            return false;
        };
        let fresh = |r: &ResourceId| !of.contains_key(r) || footprint.first_written.contains(r);
        if !footprint.touched.iter().all(fresh) {
            return false;
        }
        running.iter().all(|&i| {
            let other = &self.flights[i].footprint;
            let shared = |a: &HashSet<ResourceId>, b: &HashSet<ResourceId>| {
                a.iter().all(|r| !b.contains(r) || of.contains_key(r))
            };
            shared(&footprint.written, &other.touched) && shared(&other.written, &footprint.touched)
        })
    }

    /// Second copies of every resource the frame writes, within [`TWIN_BUDGET_BYTES`] per
    /// device and on the host.
    fn make_twins(&self, footprint: &Footprint) -> Twins<B> {
        let mut written: Vec<ResourceId> = footprint.written.iter().copied().collect();
        written.sort();
        if let Some(r) = written
            .iter()
            .find(|r| !footprint.first_written.contains(r))
        {
            let label = self
                .plan
                .resources
                .get(r.0)
                .map_or("?", |d| d.label.as_str());
            return Twins::Unavailable(format!(
                "frames read {label} before writing it (state carried from frame to frame)"
            ));
        }
        let mut bytes: HashMap<Placement, u64> = HashMap::new();
        for r in &written {
            let Some(d) = self.plan.resources.get(r.0) else {
                return Twins::Unavailable(format!("resource {r:?} is not the plan's"));
            };
            *bytes.entry(d.placement).or_default() += d.desc.bytes() as u64;
        }
        if let Some((p, b)) = bytes.iter().find(|(_, b)| **b > TWIN_BUDGET_BYTES) {
            return Twins::Unavailable(format!(
                "a second copy of what frames write would take {b} bytes on {p:?}"
            ));
        }
        let base = self.plan.resources.len();
        let (mut mems, mut of, mut origin) = (Vec::new(), HashMap::new(), Vec::new());
        for r in written {
            let d = &self.plan.resources[r.0];
            let backing = match d.placement {
                Placement::Host => Backing::Host(Mutex::new(HostBuf::zeroed(d.desc.bytes()))),
                Placement::Device(dev) => {
                    let label = format!("{} (twin)", d.label);
                    match self.exec.backend().alloc(dev, &d.desc, &label) {
                        Ok(m) => Backing::Device(m, d.desc),
                        Err(e) => return Twins::Unavailable(format!("allocating {label}: {e}")),
                    }
                }
            };
            of.insert(r, ResourceId(base + mems.len()));
            mems.push(backing);
            origin.push(r);
        }
        Twins::Ready {
            mems: Arc::new(mems),
            of,
            origin,
        }
    }

    /// Waits for the running frame at `i` in the queue and reads its output, so its slot is
    /// free for the next frame.
    fn settle_at(&mut self, i: usize) {
        let slot = self.flights[i].slot;
        let state = std::mem::replace(
            &mut self.flights[i].state,
            FlightState::Done(Err(RunError::Host {
                label: "frame".into(),
                message: "settled twice".into(),
            })),
        );
        let fresh = self.flights[i].footprint.writes_first(self.plan.output);
        let done = self.conclude(slot, self.flights[i].beside, fresh, state);
        self.flights[i].state = FlightState::Done(done);
    }

    fn settle(&mut self, flight: Flight<B>) -> Result<Frame, RunError> {
        let fresh = flight.footprint.writes_first(self.plan.output);
        self.conclude(flight.slot, flight.beside, fresh, flight.state)
    }

    /// The frame of a finished run: every node's check of what it produced, then its output.
    fn conclude(
        &self,
        slot: usize,
        overlapped: bool,
        fresh_output: bool,
        state: FlightState<B>,
    ) -> Result<Frame, RunError> {
        let (run, meta, started_ns, t0) = match state {
            FlightState::Done(r) => return r,
            FlightState::Running {
                run,
                meta,
                started_ns,
                t0,
            } => (run, meta, started_ns, t0),
        };
        let records = run.wait(&|_, _| {})?;
        // A resource as this frame's slot holds it.
        let at = |r: ResourceId| -> &Backing<B> {
            match (&self.twins, slot) {
                (Twins::Ready { mems, of, .. }, 1) => match of.get(&r) {
                    Some(t) => &mems[t.0 - self.plan.resources.len()],
                    None => &self.mems[r.0],
                },
                _ => &self.mems[r.0],
            }
        };
        // What the frame produced, checked on the host by the nodes that know what to expect.
        let read = |r: ResourceId, f: &mut dyn FnMut(&[u8])| match at(r) {
            Backing::Host(h) => {
                f(h.lock().bytes());
                true
            }
            _ => false,
        };
        for (i, inst) in self.plan.instances.iter().enumerate() {
            let Some(n) = inst.node_index() else { continue };
            let ctx = AfterFrameCtx {
                plan: &self.plan,
                instance: i,
                read: &read,
                meta: &meta,
            };
            self.graph
                .node(n)
                .node
                .after_frame(&ctx)
                .map_err(|e| RunError::Check {
                    label: inst.label.clone(),
                    device: match inst.placement {
                        Placement::Host => "host".into(),
                        Placement::Device(d) => {
                            self.plan.device(d).map_or("?".into(), |i| i.label())
                        }
                    },
                    message: e.0,
                })?;
        }
        let out = self.plan.output;
        let output = match at(out) {
            Backing::Host(h) => {
                let mut h = h.lock();
                // A frame that writes its output whole before reading it does not see what was
                // there: a spare buffer can take its place, and the frame keeps these bytes.
                let spare = fresh_output.then(|| self.spare.lock().pop()).flatten();
                match spare {
                    Some(s) if s.len() == h.len() => std::mem::replace(&mut *h, s),
                    _ => h.clone(),
                }
            }
            _ => unreachable!("the plan puts the output on the host"),
        };
        let output_meta = meta.get(out).and_then(|m| m.value.clone());
        Ok(Frame {
            output,
            output_meta,
            records,
            wall_ns: t0.elapsed().as_nanos() as u64,
            started_ns,
            overlapped,
        })
    }
}
