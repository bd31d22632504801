//! A session: a graph planned on devices with its subject loaded (resources allocated, setup
//! run), then frames, one at a time or two in flight on second copies ("twins") of what frames
//! write, their output buffers recycled.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;
use std::time::Instant;

use parking_lot::Mutex;

use super::executor::{Backing, Memory, Running};
use super::{CommandRecord, Executor, Frame, RunError};
use crate::backend::Backend;
use crate::command::Command;
use crate::device::Placement;
use crate::graph::Graph;
use crate::mem::{HostBuf, ResourceId};
use crate::node::{Node, SubjectOf, ViewOf, Vocabulary};
use crate::plan::Plan;
use crate::record::{AfterFrameCtx, AfterSetupCtx, MetaMap, Pass, record};

/// A graph planned on devices with its subject loaded: resources allocated and setup done, so
/// frames only run the per-frame commands (the paper's render slot).
pub struct Session<B: Backend, N: Node> {
    exec: Executor<B>,
    graph: Arc<Graph<N>>,
    plan: Arc<Plan<N::V>>,
    mems: Arc<Vec<Backing<B>>>,
    subject: Arc<SubjectOf<N>>,
    setup_meta: MetaMap<N::V>,
    /// The setup's commands (uploads, pre-filters; none when streamed: frames set up then).
    pub setup_records: Vec<CommandRecord>,
    /// Host clock of the executor when setup began (allocations included), and its wall time.
    pub setup_started_ns: u64,
    pub setup_wall_ns: u64,
    twins: Twins<B>,
    /// Frames submitted and not yet taken, oldest first.
    flights: VecDeque<Flight<B, N::V>>,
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

struct Flight<B: Backend, V: Vocabulary> {
    /// 0: the plan's resources; 1: their twins.
    slot: usize,
    beside: bool,
    footprint: Footprint,
    state: FlightState<B, V>,
}

enum FlightState<B: Backend, V: Vocabulary> {
    Running {
        run: Running<B>,
        meta: MetaMap<V>,
        started_ns: u64,
        t0: Instant,
    },
    Done(Result<Frame<V>, RunError>),
}

impl<B: Backend, N: Node> Session<B, N> {
    pub fn new(
        exec: &Executor<B>,
        graph: Arc<Graph<N>>,
        plan: Plan<N::V>,
        subject: Arc<SubjectOf<N>>,
    ) -> Result<Self, RunError> {
        Session::with_progress(exec, graph, plan, subject, &|_, _| {})
    }

    /// As [`Session::new`], reporting setup commands (uploads, pre-filters) as they complete.
    pub fn with_progress(
        exec: &Executor<B>,
        graph: Arc<Graph<N>>,
        plan: Plan<N::V>,
        subject: Arc<SubjectOf<N>>,
        progress: &dyn Fn(usize, usize),
    ) -> Result<Self, RunError> {
        let setup_started_ns = exec.now_ns();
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
        let (mut setup_meta, setup_records) = if plan.stream_slots.is_some() {
            // Streamed parts are set up inside every frame.
            (MetaMap::default(), Vec::new())
        } else {
            let (commands, meta) = record(
                &graph,
                &plan,
                Pass::Setup,
                &*subject,
                None,
                &MetaMap::default(),
            )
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
            subject,
            setup_meta,
            setup_records,
            setup_started_ns,
            setup_wall_ns: t0.elapsed().as_nanos() as u64,
            twins: Twins::Untried,
            flights: VecDeque::new(),
            spare: Mutex::new(Vec::new()),
        })
    }

    pub fn plan(&self) -> &Plan<N::V> {
        &self.plan
    }

    /// What the session was loaded with.
    pub fn subject(&self) -> &SubjectOf<N> {
        &self.subject
    }

    pub fn subject_arc(&self) -> Arc<SubjectOf<N>> {
        self.subject.clone()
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
    pub fn render(&mut self, view: &ViewOf<N>) -> Result<Frame<N::V>, RunError> {
        self.submit(view)?;
        let flight = self.flights.pop_back().expect("the frame just submitted");
        self.settle(flight)
    }

    /// Records one frame for `view` and starts it; [`Session::finish`] takes the frames in
    /// the order they were submitted. A frame runs beside the one before it (on second copies
    /// of what frames write) when neither touches what the other writes and it reads nothing
    /// an earlier frame left behind; otherwise it waits for the earlier one. So a sweep keeps
    /// the devices marching while the host downloads, composites and checks the last view.
    pub fn submit(&mut self, view: &ViewOf<N>) -> Result<(), RunError> {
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
            &*self.subject,
            Some(view),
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
    pub fn finish(&mut self) -> Option<Result<Frame<N::V>, RunError>> {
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

    fn settle(&mut self, flight: Flight<B, N::V>) -> Result<Frame<N::V>, RunError> {
        let fresh = flight.footprint.writes_first(self.plan.output);
        self.conclude(flight.slot, flight.beside, fresh, flight.state)
    }

    /// The frame of a finished run: every node's check of what it produced, then its output.
    fn conclude(
        &self,
        slot: usize,
        overlapped: bool,
        fresh_output: bool,
        state: FlightState<B, N::V>,
    ) -> Result<Frame<N::V>, RunError> {
        let (run, meta, started_ns, t0) = match state {
            FlightState::Done(r) => return r,
            FlightState::Running {
                run,
                meta,
                started_ns,
                t0,
            } => (run, meta, started_ns, t0),
        };
        let records = run.wait(None)?;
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
