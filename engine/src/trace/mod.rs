//! Traces and per-node profiles of executed frames.
//!
//! A [`Trace`] turns frames' [`CommandRecord`]s and the [`Plan`] into typed [`TraceEvent`]s.
//! As in timely-dataflow's logging, what is fixed is described once (the backend and its clock,
//! each device, each queue, each node instance) and later events refer to it by id, so a long
//! trace repeats no labels. [`Trace::to_chrome_json`] writes the Chrome trace-event format,
//! which Perfetto (ui.perfetto.dev) and chrome://tracing open: one process per device plus one
//! for the host, one thread per command queue, one complete event per command, flow arrows for
//! cross-queue waits, and a span per frame.
//!
//! [`profile`] sums the same records per node and device, for a table of where frame time goes.

use std::collections::HashMap;
use std::fmt;
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;
use serde_json::{Value, json};

use crate::backend::{Backend, DeviceTiming};
use crate::device::{ContextId, DeviceId, Lane, Placement, Queue};
use crate::exec::{CommandRecord, Frame, Session};
use crate::node::Node;
use crate::plan::Plan;
use crate::schedule::Wait;

/// What a device's timestamps measure.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum DeviceClock {
    /// The device's profiling counter (OpenCL `CL_PROFILING_COMMAND_*`), offset to the host
    /// clock by an estimate (see [`ClockOffset`]).
    Profiling,
    /// A backend's virtual clock (the simulated backend's cost model): its durations are
    /// modelled, not measured, and only the offset places them in host time.
    Virtual,
}

impl DeviceClock {
    /// The clock of a backend, from its [`Backend::name`].
    pub fn of_backend(name: &str) -> DeviceClock {
        if name == "simulated" {
            DeviceClock::Virtual
        } else {
            DeviceClock::Profiling
        }
    }
}

/// Index of a queue in a trace's `Queue` events.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct QueueId(pub usize);

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum DependencyKind {
    /// The producer's event was in the consumer's wait list (same context).
    Event,
    /// The consumer's enqueuing thread blocked until the producer completed (host or another
    /// context).
    Host,
}

/// One device's clock offset in one frame: `host_ns = device_ns + offset_ns`.
///
/// Method (OpenCL has `clGetDeviceAndHostTimer`, PoCL does not, and the simulated clock has no
/// host counterpart): the executor stamps `host_enqueue_ns` just before it calls the driver and
/// the driver stamps `queued` inside the enqueue call, so `host_enqueue_ns - queued_ns` is a
/// lower bound of the offset for every command; likewise the executor stamps `host_done_ns`
/// after it has seen the command complete, so `host_done_ns - end_ns` is an upper bound. The
/// estimate is the largest lower bound (the command whose enqueue call the driver stamped
/// soonest): it never places a command's start before the host enqueued it nor, when the
/// device clock is consistent, its end after the host saw it done. The true offset lies in
/// `[offset_ns, offset_ns + error_bound_ns]`. The median would be a worse estimate: every
/// sample errs in the same direction, by each call's own latency. Offsets are estimated per
/// frame, which follows drift between the clocks; a frame with few device commands has a
/// looser bound.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ClockOffset {
    pub frame: u64,
    pub device: DeviceId,
    pub offset_ns: i64,
    /// Width of the interval the true offset lies in; `None` when the bounds contradict each
    /// other (a virtual clock, or a device clock that is not monotonic with the host's).
    pub error_bound_ns: Option<u64>,
    /// Commands with device timestamps the estimate used.
    pub samples: usize,
}

pub const ALIGNMENT_METHOD: &str = "per frame and device, offset = max over commands of \
(host_enqueue_ns - queued_ns), the tightest lower bound because the driver stamps `queued` \
during the enqueue call the host stamped just before; error bound = min(host_done_ns - end_ns) \
- offset, since the host sees completion after `end`";

/// A trace event. Descriptions (`Begin`, `Device`, `Queue`, `Instance`) come before the events
/// that refer to them by id.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum TraceEvent {
    /// First event: who produced the timestamps.
    Begin {
        backend: String,
        clock: DeviceClock,
    },
    /// A device (a process in the Chrome trace).
    Device {
        device: DeviceId,
        label: String,
        name: String,
        platform: String,
        context: ContextId,
    },
    /// A command queue (a thread in the Chrome trace).
    Queue {
        id: QueueId,
        queue: Queue,
        name: String,
    },
    /// A plan instance; `id` is its index in `Plan::instances`, as in `CommandRecord::instance`.
    Instance {
        id: usize,
        label: String,
        /// The label without part indices: `march[2]` -> `march`.
        node: String,
        part: Option<usize>,
        placement: Placement,
    },
    /// A frame, host clock.
    Frame {
        frame: u64,
        start_ns: u64,
        wall_ns: u64,
        commands: usize,
    },
    ClockOffset(ClockOffset),
    /// One command. `start_ns`/`end_ns` are host clock (ns since the executor started): the
    /// device's profiling timestamps plus the frame's offset, or the host span for host
    /// commands and commands without device timing.
    Command {
        frame: u64,
        step: usize,
        instance: usize,
        queue: QueueId,
        what: String,
        bytes: usize,
        host_enqueue_ns: u64,
        host_done_ns: u64,
        start_ns: u64,
        end_ns: u64,
        /// Raw timestamps in the device's clock.
        device: Option<DeviceTiming>,
    },
    /// Step `to_step` waited for `from_step` on another queue.
    Dependency {
        frame: u64,
        from_step: usize,
        to_step: usize,
        kind: DependencyKind,
    },
}

#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("encoding the trace: {0}")]
    Json(#[from] serde_json::Error),
}

/// The instance label without part indices: `march[2]` -> `march`,
/// `stage[march[0].tile->host]` -> `stage[march.tile->host]`.
pub fn node_name(label: &str) -> String {
    let mut out = String::with_capacity(label.len());
    let mut rest = label;
    while let Some(open) = rest.find('[') {
        let after = &rest[open + 1..];
        let digits = after.bytes().take_while(u8::is_ascii_digit).count();
        out.push_str(&rest[..open]);
        if digits > 0 && after.as_bytes().get(digits) == Some(&b']') {
            rest = &after[digits + 1..];
        } else {
            out.push('[');
            rest = after;
        }
    }
    out.push_str(rest);
    out
}

/// The kernel a record launched (`CommandRecord::what` is the entry point for launches and
/// `upload N B`/`copy N B` for transfers, as `Command::what` writes it).
pub fn kernel_name(what: &str) -> Option<&str> {
    if what.starts_with("upload ") || what.starts_with("copy ") {
        None
    } else {
        Some(what)
    }
}

/// Each device's clock offset in one frame (see [`ClockOffset`]).
pub fn clock_offsets(frame: u64, records: &[CommandRecord]) -> Vec<ClockOffset> {
    let mut by_device: Vec<(DeviceId, i128, i128, usize)> = Vec::new();
    for r in records {
        let (Queue::Device(d, _), Some(t)) = (r.queue, r.device) else {
            continue;
        };
        let lower = r.host_enqueue_ns as i128 - t.queued_ns as i128;
        let upper = r.host_done_ns as i128 - t.end_ns as i128;
        match by_device.iter_mut().find(|e| e.0 == d) {
            Some(e) => {
                e.1 = e.1.max(lower);
                e.2 = e.2.min(upper);
                e.3 += 1;
            }
            None => by_device.push((d, lower, upper, 1)),
        }
    }
    by_device.sort_by_key(|e| e.0);
    by_device
        .into_iter()
        .map(|(device, lower, upper, samples)| ClockOffset {
            frame,
            device,
            offset_ns: lower.clamp(i64::MIN as i128, i64::MAX as i128) as i64,
            error_bound_ns: u64::try_from(upper - lower).ok(),
            samples,
        })
        .collect()
}

/// A record's span in the host clock, given its device's offset.
fn host_span(r: &CommandRecord, offsets: &[ClockOffset]) -> (u64, u64) {
    let offset = match r.queue {
        Queue::Device(d, _) => offsets.iter().find(|o| o.device == d),
        Queue::Host => None,
    };
    match (r.device, offset) {
        (Some(t), Some(o)) => {
            let at = |ns: u64| (ns as i128 + o.offset_ns as i128).clamp(0, u64::MAX as i128) as u64;
            (at(t.start_ns), at(t.end_ns.max(t.start_ns)))
        }
        _ => (r.host_enqueue_ns, r.host_done_ns.max(r.host_enqueue_ns)),
    }
}

fn queue_name(q: Queue) -> String {
    match q {
        Queue::Host => "host".into(),
        Queue::Device(_, Lane::Compute(0)) => "compute".into(),
        Queue::Device(_, Lane::Compute(k)) => format!("compute{k}"),
        Queue::Device(_, Lane::Transfer) => "transfer".into(),
    }
}

/// Typed events of the frames pushed so far, for one plan.
#[derive(Clone, Debug)]
pub struct Trace {
    events: Vec<TraceEvent>,
    queues: Vec<Queue>,
    instances: usize,
    frames: u64,
}

impl Trace {
    /// A trace of `plan` run on a backend named `backend` ([`Backend::name`]).
    pub fn new(plan: &Plan, backend: &str) -> Trace {
        let mut t = Trace {
            events: vec![TraceEvent::Begin {
                backend: backend.to_string(),
                clock: DeviceClock::of_backend(backend),
            }],
            queues: Vec::new(),
            instances: plan.instances.len(),
            frames: 0,
        };
        t.queue_id(Queue::Host);
        for d in &plan.devices {
            t.events.push(TraceEvent::Device {
                device: d.id,
                label: d.label(),
                name: d.name.clone(),
                platform: d.platform.clone(),
                context: d.context,
            });
            for k in 0..d.compute_queues.max(1) {
                t.queue_id(Queue::Device(d.id, Lane::Compute(k)));
            }
            t.queue_id(Queue::Device(d.id, Lane::Transfer));
        }
        for (id, inst) in plan.instances.iter().enumerate() {
            t.events.push(TraceEvent::Instance {
                id,
                label: inst.label.clone(),
                node: node_name(&inst.label),
                part: inst.part,
                placement: inst.placement,
            });
        }
        t
    }

    /// A trace of a session's plan and backend.
    pub fn for_session<B: Backend, N: Node>(session: &Session<B, N>) -> Trace {
        Trace::new(session.plan(), session.executor().backend().name())
    }

    /// The id of queue `q`, describing it first if it is new.
    fn queue_id(&mut self, q: Queue) -> QueueId {
        if let Some(i) = self.queues.iter().position(|&x| x == q) {
            return QueueId(i);
        }
        let id = QueueId(self.queues.len());
        self.queues.push(q);
        self.events.push(TraceEvent::Queue {
            id,
            queue: q,
            name: queue_name(q),
        });
        id
    }

    /// Appends a frame; returns its number (0, 1, ...).
    pub fn push_frame(&mut self, frame: &Frame) -> u64 {
        self.push_records(&frame.records, frame.started_ns, frame.wall_ns)
    }

    /// Appends a frame given its records and host start and wall time.
    pub fn push_records(
        &mut self,
        records: &[CommandRecord],
        started_ns: u64,
        wall_ns: u64,
    ) -> u64 {
        let frame = self.frames;
        self.frames += 1;
        self.events.push(TraceEvent::Frame {
            frame,
            start_ns: started_ns,
            wall_ns,
            commands: records.len(),
        });
        let offsets = clock_offsets(frame, records);
        self.events
            .extend(offsets.iter().copied().map(TraceEvent::ClockOffset));
        for r in records {
            let queue = self.queue_id(r.queue);
            let (start_ns, end_ns) = host_span(r, &offsets);
            self.events.push(TraceEvent::Command {
                frame,
                step: r.step,
                instance: r.instance,
                queue,
                what: r.what.clone(),
                bytes: r.bytes,
                host_enqueue_ns: r.host_enqueue_ns,
                host_done_ns: r.host_done_ns,
                start_ns,
                end_ns,
                device: r.device,
            });
        }
        for r in records {
            for w in &r.waits {
                let kind = match w {
                    Wait::Event(_) => DependencyKind::Event,
                    Wait::Host(_) => DependencyKind::Host,
                };
                self.events.push(TraceEvent::Dependency {
                    frame,
                    from_step: w.step(),
                    to_step: r.step,
                    kind,
                });
            }
        }
        frame
    }

    pub fn events(&self) -> &[TraceEvent] {
        &self.events
    }

    /// Frames pushed so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Instances the plan described.
    pub fn instances(&self) -> usize {
        self.instances
    }

    /// The Chrome trace-event JSON object (`traceEvents`, `displayTimeUnit`, `otherData`).
    pub fn to_chrome_json(&self) -> Value {
        chrome_json(&self.events)
    }

    /// Writes [`Trace::to_chrome_json`] to `path` atomically (a temporary file beside it, then a
    /// rename).
    pub fn write_chrome(&self, path: &Path) -> Result<(), TraceError> {
        let bytes = serde_json::to_vec(&self.to_chrome_json())?;
        write_atomic(path, &bytes)
    }
}

const HOST_PID: u64 = 1;
const FRAMES_TID: u64 = 1;

fn pid_of(q: Queue) -> u64 {
    match q {
        Queue::Host => HOST_PID,
        Queue::Device(d, _) => 2 + d.0 as u64,
    }
}

/// Chrome trace timestamps are microseconds; fractions keep nanoseconds.
fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn meta(name: &str, pid: u64, tid: Option<u64>, args: Value) -> Value {
    let mut e = json!({"ph": "M", "name": name, "pid": pid, "args": args});
    if let Some(tid) = tid {
        e["tid"] = json!(tid);
    }
    e
}

/// Chrome trace-event JSON from typed events; the inverse view of [`Trace::push_records`].
pub fn chrome_json(events: &[TraceEvent]) -> Value {
    let mut out: Vec<Value> = Vec::new();
    let mut other = serde_json::Map::new();
    let mut offsets: Vec<Value> = Vec::new();
    // Chrome thread ids are global: the frames thread is 1, queue k is k + 2.
    let mut queues: HashMap<QueueId, (u64, u64, Queue)> = HashMap::new();
    let mut instances: HashMap<usize, (&str, &str)> = HashMap::new();
    let mut commands: HashMap<(u64, usize), (u64, u64, f64)> = HashMap::new();
    let mut frame_offsets: HashMap<(u64, DeviceId), i64> = HashMap::new();
    let mut next_flow = 0u64;

    out.push(meta(
        "process_name",
        HOST_PID,
        None,
        json!({"name": "host"}),
    ));
    out.push(meta(
        "process_sort_index",
        HOST_PID,
        None,
        json!({"sort_index": 0}),
    ));
    out.push(meta(
        "thread_name",
        HOST_PID,
        Some(FRAMES_TID),
        json!({"name": "frames"}),
    ));
    out.push(meta(
        "thread_sort_index",
        HOST_PID,
        Some(FRAMES_TID),
        json!({"sort_index": 0}),
    ));

    for e in events {
        match e {
            TraceEvent::Begin { backend, clock } => {
                other.insert("generator".into(), json!("drr-engine trace"));
                other.insert("backend".into(), json!(backend));
                let note = match clock {
                    DeviceClock::Profiling => {
                        "device timestamps are OpenCL profiling counters, shifted onto the host clock"
                    }
                    DeviceClock::Virtual => {
                        "device timestamps are the simulated backend's virtual clock (a cost model, \
                         not measurements), shifted into each frame's host time"
                    }
                };
                other.insert("device_clock".into(), json!(clock));
                other.insert("device_clock_note".into(), json!(note));
                other.insert("host_clock".into(), json!("ns since the executor started"));
            }
            TraceEvent::Device {
                device,
                label,
                name,
                platform,
                ..
            } => {
                let pid = 2 + device.0 as u64;
                out.push(meta(
                    "process_name",
                    pid,
                    None,
                    json!({"name": format!("{label}: {name} ({platform})")}),
                ));
                out.push(meta(
                    "process_sort_index",
                    pid,
                    None,
                    json!({"sort_index": 1 + device.0}),
                ));
            }
            TraceEvent::Queue { id, queue, name } => {
                let (pid, tid) = (pid_of(*queue), id.0 as u64 + 2);
                queues.insert(*id, (pid, tid, *queue));
                out.push(meta("thread_name", pid, Some(tid), json!({"name": name})));
                out.push(meta(
                    "thread_sort_index",
                    pid,
                    Some(tid),
                    json!({"sort_index": tid}),
                ));
            }
            TraceEvent::Instance {
                id, label, node, ..
            } => {
                instances.insert(*id, (label.as_str(), node.as_str()));
            }
            TraceEvent::Frame {
                frame,
                start_ns,
                wall_ns,
                commands,
            } => out.push(json!({
                "ph": "X", "cat": "frame", "name": format!("frame {frame}"),
                "pid": HOST_PID, "tid": FRAMES_TID, "ts": us(*start_ns), "dur": us(*wall_ns),
                "args": {"frame": frame, "commands": commands, "wall_ns": wall_ns},
            })),
            TraceEvent::ClockOffset(o) => {
                frame_offsets.insert((o.frame, o.device), o.offset_ns);
                offsets.push(json!(o));
            }
            TraceEvent::Command {
                frame,
                step,
                instance,
                queue,
                what,
                bytes,
                host_enqueue_ns,
                host_done_ns,
                start_ns,
                end_ns,
                device,
            } => {
                let (pid, tid, q) = queues.get(queue).copied().unwrap_or((0, 0, Queue::Host));
                let (label, node) = instances.get(instance).copied().unwrap_or(("?", "?"));
                let kernel = kernel_name(what);
                let cat = match (pid, kernel) {
                    (HOST_PID, _) => "host",
                    (_, Some(_)) => "kernel",
                    (_, None) => "transfer",
                };
                let mut args = json!({
                    "frame": frame, "step": step, "instance": instance, "node": node,
                    "what": what, "bytes": bytes,
                    "host_enqueue_ns": host_enqueue_ns, "host_done_ns": host_done_ns,
                });
                if let Some(k) = kernel {
                    args["kernel"] = json!(k);
                }
                if let Some(t) = device {
                    args["queued_ns"] = json!(t.queued_ns);
                    args["submit_ns"] = json!(t.submit_ns);
                    args["start_ns"] = json!(t.start_ns);
                    args["end_ns"] = json!(t.end_ns);
                    if let Queue::Device(d, _) = q {
                        if let Some(o) = frame_offsets.get(&(*frame, d)) {
                            args["clock_offset_ns"] = json!(o);
                        }
                    }
                }
                let ts = us(*start_ns);
                let dur = us(end_ns - start_ns);
                commands.insert((*frame, *step), (pid, tid, ts + dur / 2.0));
                out.push(json!({
                    "ph": "X", "cat": cat, "name": label, "pid": pid, "tid": tid,
                    "ts": ts, "dur": dur, "args": args,
                }));
            }
            TraceEvent::Dependency { .. } => {}
        }
    }
    // Flows after every command, so both ends are known. Each end sits at the middle of its
    // slice, where Perfetto binds it unambiguously even to back-to-back slices.
    for e in events {
        let TraceEvent::Dependency {
            frame,
            from_step,
            to_step,
            kind,
        } = e
        else {
            continue;
        };
        let (Some(&(fp, ft, fts)), Some(&(tp, tt, tts))) = (
            commands.get(&(*frame, *from_step)),
            commands.get(&(*frame, *to_step)),
        ) else {
            continue;
        };
        let (name, cat) = match kind {
            DependencyKind::Event => ("event wait", "dependency"),
            DependencyKind::Host => ("host wait", "dependency"),
        };
        let id = next_flow;
        next_flow += 1;
        out.push(json!({"ph": "s", "id": id, "name": name, "cat": cat,
            "pid": fp, "tid": ft, "ts": fts}));
        out.push(
            json!({"ph": "f", "bp": "e", "id": id, "name": name, "cat": cat,
            "pid": tp, "tid": tt, "ts": tts}),
        );
    }
    other.insert(
        "clock_alignment".into(),
        json!({"method": ALIGNMENT_METHOD, "offsets": offsets}),
    );
    json!({
        "traceEvents": out,
        "displayTimeUnit": "ns",
        "otherData": other,
    })
}

/// Process ids of part `k` of a merged trace start here.
const MERGE_PID_STRIDE: u64 = 1000;

/// Merges Chrome traces of several processes (for example MPI ranks) into one: part `k`'s
/// processes become a group of their own, their pids moved to `(k + 1) * 1000 + pid`, their
/// names prefixed by the part's label and sorted after the earlier parts'; its timestamps move
/// by `shift_ns` (onto a common clock) and its flow ids stay distinct. Each part's `otherData`
/// is kept under `otherData.parts`.
pub fn merge_chrome(parts: &[(String, i64, Value)]) -> Value {
    let mut out: Vec<Value> = Vec::new();
    let mut other_parts = Vec::new();
    for (k, (label, shift_ns, trace)) in parts.iter().enumerate() {
        let base = (k as u64 + 1) * MERGE_PID_STRIDE;
        let shift_us = *shift_ns as f64 / 1000.0;
        for e in trace["traceEvents"].as_array().into_iter().flatten() {
            let mut e = e.clone();
            if let Some(pid) = e["pid"].as_u64() {
                e["pid"] = json!(base + pid);
            }
            if let Some(ts) = e["ts"].as_f64() {
                e["ts"] = json!(ts + shift_us);
            }
            if let Some(id) = e["id"].as_u64() {
                e["id"] = json!(((k as u64) << 40) | id);
            }
            if e["ph"] == "M" {
                match e["name"].as_str() {
                    Some("process_name") => {
                        let name = e["args"]["name"].as_str().unwrap_or("").to_string();
                        e["args"]["name"] = json!(format!("{label}: {name}"));
                    }
                    Some("process_sort_index") => {
                        let i = e["args"]["sort_index"].as_u64().unwrap_or(0);
                        e["args"]["sort_index"] = json!(base + i);
                    }
                    _ => {}
                }
            }
            out.push(e);
        }
        other_parts
            .push(json!({"label": label, "shift_ns": shift_ns, "otherData": trace["otherData"]}));
    }
    json!({
        "traceEvents": out,
        "displayTimeUnit": "ns",
        "otherData": {"generator": "drr-engine merged trace", "parts": other_parts},
    })
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TraceError> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let io = |source| TraceError::Io {
        path: path.display().to_string(),
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file name",
        ))
    })?;
    let tmp = dir.join(format!(
        ".{}.tmp{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// One frame's records and host wall time, as [`profile`] reads them.
#[derive(Clone, Copy, Debug)]
pub struct FrameRecords<'a> {
    pub records: &'a [CommandRecord],
    pub wall_ns: u64,
    /// Host clock at the frame's start: frames in flight together overlap in wall time,
    /// which the profile counts once.
    pub started_ns: u64,
}

impl<'a> From<&'a Frame> for FrameRecords<'a> {
    fn from(f: &'a Frame) -> Self {
        FrameRecords {
            records: &f.records,
            wall_ns: f.wall_ns,
            started_ns: f.started_ns,
        }
    }
}

/// One node on one device.
#[derive(Clone, Debug, Serialize)]
pub struct ProfileRow {
    /// `host` or the device label (`gpu0`).
    pub device: String,
    pub placement: Placement,
    pub node: String,
    /// Commands over all frames.
    pub commands: usize,
    /// Summed command durations over all frames.
    pub time_ns: u64,
    /// Fraction of the device's summed command time; a device's shares sum to 1.
    pub share: f64,
}

/// One device (or the host).
#[derive(Clone, Debug, Serialize)]
pub struct DeviceProfile {
    pub device: String,
    pub placement: Placement,
    /// Summed command durations over all frames (overlapping queues count twice).
    pub work_ns: u64,
    /// Time at least one of its queues was busy, over all frames.
    pub busy_ns: u64,
    /// `busy_ns` over the frames' summed wall time.
    pub busy_fraction: f64,
}

/// Where frame time goes, per node and device (cf. the paper's Fig. 5 breakdown).
#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    pub frames: usize,
    /// Summed host wall time of the frames.
    pub wall_ns: u64,
    /// By device (host first, then plan order), then by first appearance.
    pub rows: Vec<ProfileRow>,
    pub devices: Vec<DeviceProfile>,
    /// Mean over frames of the longest chain of command durations through the dependencies
    /// (waits, and in-order queues): no schedule on these queues makes a frame shorter.
    pub critical_path_ns: f64,
    /// The instance labels along the longest frame's critical path.
    pub critical_path: Vec<String>,
}

fn device_label(plan: &Plan, p: Placement) -> String {
    match p {
        Placement::Host => "host".into(),
        Placement::Device(d) => plan
            .device(d)
            .map_or_else(|| format!("device{}", d.0), |i| i.label()),
    }
}

/// Critical path of one frame: (length, steps along it).
fn critical_path(records: &[CommandRecord], durations: &[u64]) -> (u64, Vec<usize>) {
    let index: HashMap<usize, usize> = records
        .iter()
        .enumerate()
        .map(|(i, r)| (r.step, i))
        .collect();
    let mut best = vec![0u64; records.len()];
    let mut via: Vec<Option<usize>> = vec![None; records.len()];
    let mut last_on_queue: HashMap<Queue, usize> = HashMap::new();
    // Steps are in schedule order: waits and earlier commands of a queue come first.
    for (i, r) in records.iter().enumerate() {
        let preds = r
            .waits
            .iter()
            .filter_map(|w| index.get(&w.step()).copied())
            .chain(last_on_queue.get(&r.queue).copied())
            .filter(|&j| j < i);
        let (before, from) = preds.map(|j| (best[j], Some(j))).max().unwrap_or((0, None));
        best[i] = before + durations[i];
        via[i] = from;
        last_on_queue.insert(r.queue, i);
    }
    let Some((mut at, &length)) = best.iter().enumerate().max_by_key(|(_, b)| **b) else {
        return (0, Vec::new());
    };
    let mut path = vec![at];
    while let Some(j) = via[at] {
        path.push(j);
        at = j;
    }
    path.reverse();
    (length, path)
}

/// Total length of the union of intervals.
fn union_ns(mut spans: Vec<(u64, u64)>) -> u64 {
    spans.sort_unstable();
    let mut total = 0;
    let mut current: Option<(u64, u64)> = None;
    for (s, e) in spans {
        match current {
            Some((cs, ce)) if s <= ce => current = Some((cs, ce.max(e))),
            Some((cs, ce)) => {
                total += ce - cs;
                current = Some((s, e));
            }
            None => current = Some((s, e)),
        }
    }
    total + current.map_or(0, |(s, e)| e - s)
}

/// Per-node shares of each device's time over `frames`, busy time per device and the critical
/// path. Nodes are grouped by [`node_name`], so the parts of a per-part node on one device
/// form one row. A command's duration is device `end - start` where the backend gave
/// timestamps, else its host span.
pub fn profile(plan: &Plan, frames: &[FrameRecords<'_>]) -> Profile {
    let mut rows: Vec<ProfileRow> = Vec::new();
    let mut spans: HashMap<Placement, Vec<(u64, u64)>> = HashMap::new();
    let mut paths_ns = 0u64;
    let mut longest: (u64, Vec<String>) = (0, Vec::new());
    let mut walls = Vec::with_capacity(frames.len());
    for (k, f) in frames.iter().enumerate() {
        walls.push((f.started_ns, f.started_ns + f.wall_ns));
        let offsets = clock_offsets(k as u64, f.records);
        let mut durations = Vec::with_capacity(f.records.len());
        for r in f.records {
            let (s, e) = host_span(r, &offsets);
            let placement = r.queue.placement();
            spans.entry(placement).or_default().push((s, e));
            durations.push(e - s);
            let node = node_name(&r.label);
            match rows
                .iter_mut()
                .find(|row| row.placement == placement && row.node == node)
            {
                Some(row) => {
                    row.commands += 1;
                    row.time_ns += e - s;
                }
                None => rows.push(ProfileRow {
                    device: device_label(plan, placement),
                    placement,
                    node,
                    commands: 1,
                    time_ns: e - s,
                    share: 0.0,
                }),
            }
        }
        let (length, path) = critical_path(f.records, &durations);
        paths_ns += length;
        if length >= longest.0 {
            let mut labels: Vec<String> = path
                .into_iter()
                .map(|i| f.records[i].label.clone())
                .collect();
            // An instance's consecutive commands (a filter's ops) read as one step.
            labels.dedup();
            longest = (length, labels);
        }
    }
    let wall_ns = union_ns(walls);
    // Host first, then devices in id order; within a device, first appearance.
    rows.sort_by_key(|r| r.placement);
    let mut devices: Vec<DeviceProfile> = Vec::new();
    let mut placements: Vec<Placement> = spans.keys().copied().collect();
    placements.sort();
    for p in placements {
        let mine: Vec<&mut ProfileRow> = rows.iter_mut().filter(|r| r.placement == p).collect();
        let work_ns: u64 = mine.iter().map(|r| r.time_ns).sum();
        let n = mine.len();
        for r in mine {
            r.share = if work_ns > 0 {
                r.time_ns as f64 / work_ns as f64
            } else {
                1.0 / n as f64
            };
        }
        let busy_ns = union_ns(spans.remove(&p).unwrap_or_default());
        devices.push(DeviceProfile {
            device: device_label(plan, p),
            placement: p,
            work_ns,
            busy_ns,
            busy_fraction: if wall_ns > 0 {
                busy_ns as f64 / wall_ns as f64
            } else {
                0.0
            },
        });
    }
    Profile {
        frames: frames.len(),
        wall_ns,
        rows,
        devices,
        critical_path_ns: if frames.is_empty() {
            0.0
        } else {
            paths_ns as f64 / frames.len() as f64
        },
        critical_path: longest.1,
    }
}

impl fmt::Display for Profile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.frames.max(1) as f64;
        let ms = |ns: u64| ns as f64 / n / 1e6;
        writeln!(
            f,
            "profile over {} frame(s): {:.3} ms per frame, critical path {:.3} ms",
            self.frames,
            ms(self.wall_ns),
            self.critical_path_ns / 1e6
        )?;
        writeln!(
            f,
            "  {:<8} {:<36} {:>8} {:>12} {:>7}",
            "device", "node", "commands", "ms/frame", "share"
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "  {:<8} {:<36} {:>8} {:>12.3} {:>6.1}%",
                r.device,
                r.node,
                r.commands,
                ms(r.time_ns),
                r.share * 100.0
            )?;
        }
        writeln!(
            f,
            "  {:<8} {:>12} {:>12} {:>9}",
            "device", "busy ms", "work ms", "of frame"
        )?;
        for d in &self.devices {
            writeln!(
                f,
                "  {:<8} {:>12.3} {:>12.3} {:>8.1}%",
                d.device,
                ms(d.busy_ns),
                ms(d.work_ns),
                d.busy_fraction * 100.0
            )?;
        }
        write!(f, "  critical path: {}", self.critical_path.join(" -> "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn node_names_drop_part_indices() {
        assert_eq!(node_name("march[2]"), "march");
        assert_eq!(node_name("sum"), "sum");
        assert_eq!(
            node_name("stage[march[10].tile->host]"),
            "stage[march.tile->host]"
        );
        assert_eq!(node_name("odd[x]"), "odd[x]");
        assert_eq!(node_name("open[3"), "open[3");
    }

    #[test]
    fn unions_merge_overlaps() {
        assert_eq!(union_ns(vec![(0, 10), (5, 15), (20, 25)]), 20);
        assert_eq!(union_ns(vec![]), 0);
        assert_eq!(union_ns(vec![(3, 3)]), 0);
    }

    fn rec(step: usize, queue: Queue, h: (u64, u64), dev: Option<(u64, u64)>) -> CommandRecord {
        CommandRecord {
            step,
            label: format!("n[{step}]"),
            instance: 0,
            queue,
            what: "k".into(),
            bytes: 0,
            waits: Vec::new(),
            host_enqueue_ns: h.0,
            host_done_ns: h.1,
            device: dev.map(|(s, e)| DeviceTiming {
                queued_ns: s - 5,
                submit_ns: s - 2,
                start_ns: s,
                end_ns: e,
            }),
        }
    }

    #[test]
    fn offsets_bracket_the_true_offset() {
        // Device clock = host clock + 10000; the driver stamps `queued` 3 ns (first command)
        // and 7 ns (second) after the host's stamp; completion is seen 20 and 4 ns after `end`.
        let q = Queue::Device(DeviceId(0), Lane::Compute(0));
        let a = rec(0, q, (100, 170), Some((10_108, 10_150)));
        let b = rec(1, q, (200, 264), Some((10_212, 10_260)));
        let o = clock_offsets(0, &[a, b.clone()]);
        assert_eq!(o.len(), 1);
        assert_eq!(o[0].offset_ns, -10_000 - 3, "the tightest lower bound");
        assert_eq!(o[0].error_bound_ns, Some(4 + 3));
        assert_eq!(o[0].samples, 2);
        let (s, e) = host_span(&b, &o);
        assert!(s >= b.host_enqueue_ns && e <= b.host_done_ns);
    }

    #[test]
    fn critical_path_follows_waits_and_queues() {
        let c = Queue::Device(DeviceId(0), Lane::Compute(0));
        let t = Queue::Device(DeviceId(0), Lane::Transfer);
        let mut r = vec![
            rec(0, c, (0, 0), Some((10, 20))),
            rec(1, t, (0, 0), Some((10, 15))),
            rec(2, c, (0, 0), Some((20, 50))),
            rec(3, Queue::Host, (60, 70), None),
        ];
        r[3].waits = vec![Wait::Host(1), Wait::Host(2)];
        let d: Vec<u64> = vec![10, 5, 30, 10];
        let (len, path) = critical_path(&r, &d);
        assert_eq!(len, 50);
        assert_eq!(path, vec![0, 2, 3]);
    }
}
