//! Typed trace events: what is fixed is described once (the backend and its clock, each device,
//! each queue, each node instance) and later events refer to it by id, as in timely-dataflow's
//! logging. [`Trace`] collects them from frames' [`CommandRecord`]s.

use serde::Serialize;
use serde_json::Value;

use super::chrome::chrome_json;
use super::clock::{ClockOffset, DeviceClock, clock_offsets, host_span};
use super::{Phase, TraceError};
use crate::backend::{Backend, DeviceTiming};
use crate::device::{ContextId, DeviceId, Lane, Placement, Queue};
use crate::exec::{CommandRecord, Executor, Frame, Session};
use crate::node::{Node, Vocabulary};
use crate::plan::Plan;
use crate::schedule::Wait;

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
        /// The node's kind as written in RON (`RayMarch`), `Stage` for a transfer.
        kind: String,
        part: Option<usize>,
        placement: Placement,
    },
    /// A session's setup (allocations, uploads, pre-filters), host clock. Its commands carry
    /// `phase: Setup` and `frame: setup`.
    Setup {
        setup: u64,
        start_ns: u64,
        wall_ns: u64,
        commands: usize,
    },
    /// A program the backend built (compiled) for a device, host clock: kernel builds are setup
    /// work, though a kernel is built when it first runs.
    Build {
        device: DeviceId,
        program: String,
        options: String,
        start_ns: u64,
        wall_ns: u64,
        /// The compiler's log (its warnings); empty when it said nothing.
        log: String,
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
        phase: Phase,
        /// The frame's number, or the setup's (`phase: Setup`).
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
        phase: Phase,
        frame: u64,
        from_step: usize,
        to_step: usize,
        kind: DependencyKind,
    },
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

pub(super) fn queue_name(q: Queue) -> String {
    match q {
        Queue::Host => "host".into(),
        Queue::Device(_, Lane::Compute(0)) => "compute".into(),
        Queue::Device(_, Lane::Compute(k)) => format!("compute{k}"),
        Queue::Device(_, Lane::Transfer) => "transfer".into(),
    }
}

/// One frame's records and host wall time (or a session's setup's), as [`Trace::push_setup`]
/// and [`profile`](super::profile) read them.
#[derive(Clone, Copy, Debug)]
pub struct FrameRecords<'a> {
    pub records: &'a [CommandRecord],
    pub wall_ns: u64,
    /// Host clock at the frame's start: frames in flight together overlap in wall time,
    /// which the profile counts once.
    pub started_ns: u64,
}

impl<'a, V: Vocabulary> From<&'a Frame<V>> for FrameRecords<'a> {
    fn from(f: &'a Frame<V>) -> Self {
        FrameRecords {
            records: &f.records,
            wall_ns: f.wall_ns,
            started_ns: f.started_ns,
        }
    }
}

impl<'a> FrameRecords<'a> {
    /// A session's setup: its commands (none when streamed: frames set up then), start and
    /// wall time, allocations included.
    pub fn setup_of<B: Backend, N: Node>(session: &'a Session<B, N>) -> FrameRecords<'a> {
        FrameRecords {
            records: &session.setup_records,
            wall_ns: session.setup_wall_ns,
            started_ns: session.setup_started_ns,
        }
    }
}

/// Typed events of the setups, builds and frames pushed so far, for one plan.
#[derive(Clone, Debug)]
pub struct Trace {
    events: Vec<TraceEvent>,
    queues: Vec<Queue>,
    instances: usize,
    frames: u64,
    setups: u64,
    /// Builds of the executor already pushed (see [`Trace::push_builds`]).
    builds: usize,
}

impl Trace {
    /// A trace of `plan` run on a backend named `backend` ([`Backend::name`]).
    pub fn new<V: Vocabulary>(plan: &Plan<V>, backend: &str) -> Trace {
        let mut t = Trace {
            events: vec![TraceEvent::Begin {
                backend: backend.to_string(),
                clock: DeviceClock::of_backend(backend),
            }],
            queues: Vec::new(),
            instances: plan.instances.len(),
            frames: 0,
            setups: 0,
            builds: 0,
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
                kind: inst.node_kind.to_string(),
                part: inst.part,
                placement: inst.placement,
            });
        }
        t
    }

    /// A trace of a session's plan and backend, for its frames.
    pub fn for_session<B: Backend, N: Node>(session: &Session<B, N>) -> Trace {
        Trace::new(session.plan(), session.executor().backend().name())
    }

    /// A trace of a session that starts with its setup and the programs built so far.
    pub fn with_setup<B: Backend, N: Node>(session: &Session<B, N>) -> Trace {
        let mut t = Trace::for_session(session);
        t.push_setup(FrameRecords::setup_of(session));
        t.push_builds(session.executor());
        t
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
    pub fn push_frame<V: Vocabulary>(&mut self, frame: &Frame<V>) -> u64 {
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
        self.push_commands(Phase::Frame, frame, records);
        frame
    }

    /// Appends a session's setup (see [`FrameRecords::setup_of`]); returns its number.
    pub fn push_setup(&mut self, setup: FrameRecords<'_>) -> u64 {
        let number = self.setups;
        self.setups += 1;
        self.events.push(TraceEvent::Setup {
            setup: number,
            start_ns: setup.started_ns,
            wall_ns: setup.wall_ns,
            commands: setup.records.len(),
        });
        self.push_commands(Phase::Setup, number, setup.records);
        number
    }

    /// Appends the programs `exec`'s backend has built since the last call.
    pub fn push_builds<B: Backend>(&mut self, exec: &Executor<B>) {
        let builds = exec.backend().builds();
        for b in builds.iter().skip(self.builds) {
            self.events.push(TraceEvent::Build {
                device: b.device,
                program: b.program.to_string(),
                options: b.options.clone(),
                start_ns: exec.host_ns(b.started),
                wall_ns: b.wall_ns,
                log: b.log.clone(),
            });
        }
        self.builds = self.builds.max(builds.len());
    }

    /// Clock offsets, commands and dependencies of one setup or frame.
    fn push_commands(&mut self, phase: Phase, frame: u64, records: &[CommandRecord]) {
        let offsets = clock_offsets(phase, frame, records);
        self.events
            .extend(offsets.iter().copied().map(TraceEvent::ClockOffset));
        for r in records {
            let queue = self.queue_id(r.queue);
            let (start_ns, end_ns) = host_span(r, &offsets);
            self.events.push(TraceEvent::Command {
                phase,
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
                    phase,
                    frame,
                    from_step: w.step(),
                    to_step: r.step,
                    kind,
                });
            }
        }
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

    /// [`Trace::to_chrome_json`] encoded, for the caller to write where it likes.
    pub fn to_chrome_bytes(&self) -> Result<Vec<u8>, TraceError> {
        Ok(serde_json::to_vec(&self.to_chrome_json())?)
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
}
