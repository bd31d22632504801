//! The executor: a long-lived set of worker threads, one per device plus one for the host
//! (after Taskflow's executor). Each run hands every worker its commands in schedule order; a
//! worker enqueues a command once its dependencies are enqueued (same context: their events go
//! in the wait list) or completed (host or another context: it blocks). A failed command
//! cancels its successors and the error names the instance and device.

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{Receiver, Sender, unbounded};
use parking_lot::{Condvar, Mutex};

use super::{CommandRecord, RunError};
use crate::backend::{Backend, BackendError, DeviceArg, DeviceOp};
use crate::command::{Command, Op};
use crate::device::{DeviceId, DeviceInfo, Placement, Queue};
use crate::kernel::{Arg, CpuArg};
use crate::mem::{HostBuf, MemDesc, ResourceId};
use crate::node::Vocabulary;
use crate::plan::Plan;
use crate::schedule::{Schedule, Wait, schedule};

pub(super) enum Backing<B: Backend> {
    Host(Mutex<HostBuf>),
    Device(B::Mem, MemDesc),
    /// Freed after setup: only setup read it.
    Released,
}

/// Every resource of a session: the plan's, then the second copies of what frames write (for
/// a frame in flight beside another, see [`Session::submit`](super::Session::submit)), ids running on past the plan's.
pub(super) struct Memory<B: Backend> {
    pub plan: Arc<Vec<Backing<B>>>,
    pub twins: Option<Arc<Vec<Backing<B>>>>,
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

    /// The host clock of [`CommandRecord`]s at `at` (0 before the executor started).
    pub fn host_ns(&self, at: Instant) -> u64 {
        at.saturating_duration_since(self.inner.epoch).as_nanos() as u64
    }

    /// Schedules and runs `commands` to completion, calling `progress(done, total)` as they
    /// complete (in order).
    pub(super) fn run<V: Vocabulary>(
        &self,
        plan: &Plan<V>,
        mems: &Arc<Vec<Backing<B>>>,
        commands: Vec<Command>,
        progress: &dyn Fn(usize, usize),
    ) -> Result<Vec<CommandRecord>, RunError> {
        let mems = Memory {
            plan: mems.clone(),
            twins: None,
        };
        let home = |r: ResourceId| plan.placement_of(r);
        self.submit(plan, &home, mems, commands)?
            .wait(Some(progress))
    }

    /// Schedules `commands` and hands them to the workers; [`Running::wait`] collects them.
    /// `home` says where each resource lives (the plan's and any twins).
    pub(super) fn submit<V: Vocabulary>(
        &self,
        plan: &Plan<V>,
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
        // A job on one device queue alone (a frame on one GPU) is enqueued from this thread:
        // its steps wait only on each other's events, so nothing blocks, and the hand-over to
        // the device's worker (a thread wake-up, tens of microseconds) is saved.
        let busy: Vec<usize> = (0..=n_dev).filter(|&w| !per_worker[w].is_empty()).collect();
        if let [w] = busy[..] {
            if w < n_dev && self.inner.backend.enqueues_asynchronously() {
                for &i in &per_worker[w] {
                    job.run_step(i);
                }
                return Ok(Running { job, waited: false });
            }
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
pub(super) struct Running<B: Backend> {
    job: Arc<Job<B>>,
    waited: bool,
}

impl<B: Backend> Running<B> {
    /// Blocks until every command has completed and returns their records, or the first
    /// failure (a root cause before the cancellations it caused). With `progress`, commands
    /// are waited for in order and counted as they complete; without, the last first (on
    /// in-order queues one blocking wait instead of one per command: a frame).
    pub(super) fn wait(
        mut self,
        progress: Option<&dyn Fn(usize, usize)>,
    ) -> Result<Vec<CommandRecord>, RunError> {
        let job = self.job.clone();
        let n = job.commands.len();
        if progress.is_none() && n > 0 {
            // Its error, if any, comes back in the loop below, which orders the causes.
            let _ = job.complete(n - 1);
        }
        let progress = progress.unwrap_or(&|_, _| {});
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
