//! Commands -> [`Schedule`]: each command gets a queue and the waits that order it after the
//! commands it depends on. A pure function of the command list and where resources live, so
//! it is tested without any device.
//!
//! Dependencies come from resource hazards (read after write, write after read, write after
//! write), in recording order. A dependency is met in one of three ways:
//! - the same in-order queue: nothing to do;
//! - another queue of the same OpenCL context: an event in the wait list;
//! - anything involving the host or another context: the enqueuing thread blocks until the
//!   producer completes (OpenCL events cannot be waited on across contexts).

use std::collections::{BTreeSet, HashMap};
use std::fmt;

use serde::Serialize;

use crate::command::{Access, Command, Op};
use crate::device::{ContextId, DeviceId, Lane, Placement, Queue};
use crate::mem::ResourceId;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum Wait {
    /// Put step `n`'s event in this command's wait list.
    Event(usize),
    /// Block the enqueuing thread until step `n` has completed.
    Host(usize),
}

impl Wait {
    pub fn step(self) -> usize {
        match self {
            Wait::Event(n) | Wait::Host(n) => n,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Step {
    pub queue: Queue,
    pub waits: Vec<Wait>,
    /// Another queue or the host waits on this step, so its queue is flushed after it.
    pub flush: bool,
}

/// One step per command, same indices.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Schedule {
    pub steps: Vec<Step>,
}

#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ScheduleError {
    #[error(
        "{label}: resource {resource:?} lives where {placement:?} cannot reach it (the plan must stage it through the host)"
    )]
    Unreachable {
        label: String,
        resource: ResourceId,
        placement: Placement,
    },
}

/// Uploads of at most this many bytes are a kernel's parameters (a frame's rays): they ride the
/// compute queue, in order before the launch that reads them, so that neither waits on the
/// other queue (nor on a download queued there before them).
pub const PARAM_UPLOAD_BYTES: usize = 16 << 10;

/// The queue a command runs on: host commands on the host; transfers between host and device
/// on the device's transfer queue, but for small uploads (see [`PARAM_UPLOAD_BYTES`]); kernels
/// and device-side copies on the compute queue its instance was given.
pub fn queue_of(cmd: &Command, home: &dyn Fn(ResourceId) -> Placement) -> Queue {
    match cmd.placement {
        Placement::Host => Queue::Host,
        Placement::Device(d) => {
            let lane = match &cmd.op {
                Op::Upload { data, .. } if data.len() <= PARAM_UPLOAD_BYTES => {
                    Lane::Compute(cmd.lane)
                }
                Op::Upload { .. } => Lane::Transfer,
                Op::Copy { src, dst, .. }
                    if home(*src) == Placement::Host || home(*dst) == Placement::Host =>
                {
                    Lane::Transfer
                }
                _ => Lane::Compute(cmd.lane),
            };
            Queue::Device(d, lane)
        }
    }
}

pub fn schedule(
    cmds: &[Command],
    home: &dyn Fn(ResourceId) -> Placement,
    context: &dyn Fn(DeviceId) -> ContextId,
) -> Result<Schedule, ScheduleError> {
    let ctx_of = |p: Placement| p.device().map(context);
    let mut last_writer: HashMap<ResourceId, usize> = HashMap::new();
    let mut readers: HashMap<ResourceId, Vec<usize>> = HashMap::new();
    let mut steps: Vec<Step> = Vec::with_capacity(cmds.len());

    for (i, cmd) in cmds.iter().enumerate() {
        let queue = queue_of(cmd, home);
        // Reachability: host commands touch host memory; device commands touch memory of their
        // own context, and host memory only as the far end of a transfer.
        for (r, _) in cmd.accesses() {
            let h = home(r);
            let ok = match (cmd.placement, h) {
                (Placement::Host, Placement::Host) => true,
                (Placement::Host, Placement::Device(_)) => false,
                (Placement::Device(_), Placement::Host) => matches!(cmd.op, Op::Copy { .. }),
                (Placement::Device(_), Placement::Device(_)) => ctx_of(cmd.placement) == ctx_of(h),
            };
            if !ok {
                return Err(ScheduleError::Unreachable {
                    label: cmd.label.clone(),
                    resource: r,
                    placement: cmd.placement,
                });
            }
        }

        let mut deps = BTreeSet::new();
        for (r, acc) in cmd.accesses() {
            if let Some(&w) = last_writer.get(&r) {
                deps.insert(w);
            }
            if acc != Access::Read {
                deps.extend(readers.get(&r).into_iter().flatten().copied());
            }
        }
        for (r, acc) in cmd.accesses() {
            if acc == Access::Read {
                readers.entry(r).or_default().push(i);
            } else {
                last_writer.insert(r, i);
                readers.remove(&r);
            }
        }

        let mut waits = Vec::new();
        for j in deps {
            if j == i {
                continue;
            }
            let other = steps[j].queue;
            if other == queue {
                continue; // in-order queue
            }
            let same_context = matches!((queue, other), (Queue::Device(a, _), Queue::Device(b, _)) if context(a) == context(b));
            waits.push(if same_context {
                Wait::Event(j)
            } else {
                Wait::Host(j)
            });
        }
        for w in &waits {
            steps[w.step()].flush = true;
        }
        steps.push(Step {
            queue,
            waits,
            flush: false,
        });
    }
    Ok(Schedule { steps })
}

impl Schedule {
    /// Checks that every hazard between two commands is ordered, directly or through a chain of
    /// waits and in-order queues. Used by tests and debug builds.
    pub fn verify(&self, cmds: &[Command]) -> Result<(), String> {
        let n = self.steps.len();
        if n != cmds.len() {
            return Err("schedule and commands differ in length".into());
        }
        // before[i] = set of steps guaranteed complete before step i starts.
        let mut before: Vec<BTreeSet<usize>> = Vec::with_capacity(n);
        let mut last_on_queue: HashMap<Queue, usize> = HashMap::new();
        for (i, s) in self.steps.iter().enumerate() {
            let mut set = BTreeSet::new();
            let add = |j: usize, set: &mut BTreeSet<usize>| {
                set.insert(j);
                set.extend(before[j].iter().copied());
            };
            if let Some(&p) = last_on_queue.get(&s.queue) {
                add(p, &mut set);
            }
            for w in &s.waits {
                if w.step() >= i {
                    return Err(format!("step {i} waits on later step {}", w.step()));
                }
                if let (Wait::Event(j), Queue::Host) = (w, s.queue) {
                    return Err(format!("host step {i} has an event wait on {j}"));
                }
                add(w.step(), &mut set);
            }
            before.push(set);
            last_on_queue.insert(s.queue, i);
        }
        for i in 0..n {
            for j in 0..i {
                let conflict = cmds[i].accesses().iter().any(|(r, a)| {
                    cmds[j]
                        .accesses()
                        .iter()
                        .any(|(r2, a2)| r == r2 && (*a != Access::Read || *a2 != Access::Read))
                });
                if conflict && !before[i].contains(&j) {
                    return Err(format!(
                        "step {i} ({}) is not ordered after step {j} ({})",
                        cmds[i].label, cmds[j].label
                    ));
                }
            }
        }
        Ok(())
    }
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, s) in self.steps.iter().enumerate() {
            let waits: Vec<String> = s
                .waits
                .iter()
                .map(|w| match w {
                    Wait::Event(j) => format!("event {j}"),
                    Wait::Host(j) => format!("host {j}"),
                })
                .collect();
            writeln!(
                f,
                "{i:>4} {:?} waits [{}]{}",
                s.queue,
                waits.join(", "),
                if s.flush { " flush" } else { "" }
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::HostBytes;
    use crate::kernel::{Arg, CpuLaunch, KernelDef, ProgramSource};
    use proptest::prelude::*;

    static SRC: ProgramSource = ProgramSource {
        file: "test.cl",
        text: "",
    };
    fn nop(_: &mut CpuLaunch<'_>) -> Result<(), String> {
        Ok(())
    }
    static K: KernelDef = KernelDef {
        program: &SRC,
        entry: "k",
        cpu: nop,
    };

    /// A random world: resources homed on the host or on devices of two contexts, and commands
    /// that only touch what they may reach (as a plan guarantees).
    fn world() -> impl Strategy<Value = (Vec<Placement>, Vec<Command>)> {
        // devices 0,1 in context 0; device 2 in context 1.
        let homes = prop::collection::vec(0usize..4, 1..8).prop_map(|v| {
            v.into_iter()
                .map(|h| {
                    if h == 3 {
                        Placement::Host
                    } else {
                        Placement::Device(DeviceId(h))
                    }
                })
                .collect::<Vec<_>>()
        });
        homes
            .prop_flat_map(|homes| {
                let n = homes.len();
                let cmd = (
                    0usize..4,
                    prop::collection::vec((0..n, 0u8..3), 1..4),
                    0..n,
                    0..n,
                );
                (Just(homes), prop::collection::vec(cmd, 1..40))
            })
            .prop_map(|(homes, raw)| {
                let ctx = |p: Placement| p.device().map(|d| if d.0 == 2 { 1 } else { 0 });
                let mut cmds = Vec::new();
                for (k, (dev, args, a, b)) in raw.into_iter().enumerate() {
                    let placement = if dev == 3 {
                        Placement::Host
                    } else {
                        Placement::Device(DeviceId(dev))
                    };
                    let reach = |r: usize| {
                        homes[r] == placement
                            || (placement != Placement::Host
                                && homes[r] != Placement::Host
                                && ctx(homes[r]) == ctx(placement))
                    };
                    let op = if k % 3 == 0
                        && a != b
                        && (reach(a) || homes[a] == Placement::Host)
                        && (reach(b) || homes[b] == Placement::Host)
                        && placement != Placement::Host
                    {
                        Op::Copy {
                            src: ResourceId(a),
                            dst: ResourceId(b),
                            bytes: 4,
                        }
                    } else if k % 5 == 0 && reach(a) {
                        Op::Upload {
                            dst: ResourceId(a),
                            data: HostBytes::from_vec(vec![0; 4]),
                        }
                    } else {
                        let mut seen = BTreeSet::new();
                        let args: Vec<Arg> = args
                            .into_iter()
                            .filter(|(r, _)| reach(*r) && seen.insert(*r))
                            .map(|(r, m)| match m {
                                0 => Arg::Read(ResourceId(r)),
                                1 => Arg::Write(ResourceId(r)),
                                _ => Arg::ReadWrite(ResourceId(r)),
                            })
                            .collect();
                        Op::Launch(crate::command::Launch {
                            kernel: &K,
                            defines: vec![],
                            args,
                            global: [1, 1, 1],
                            local: None,
                        })
                    };
                    cmds.push(Command {
                        label: format!("c{k}"),
                        instance: k,
                        placement,
                        // Two compute queues per device: hazards between them need waits too.
                        lane: (k / 2 % 2) as u8,
                        op,
                    });
                }
                (homes, cmds)
            })
    }

    fn ctx(d: DeviceId) -> ContextId {
        ContextId(if d.0 == 2 { 1 } else { 0 })
    }

    proptest! {
        #[test]
        fn every_hazard_is_ordered((homes, cmds) in world()) {
            let home = |r: ResourceId| homes[r.0];
            let s = schedule(&cmds, &home, &ctx).expect("reachable by construction");
            prop_assert_eq!(s.verify(&cmds), Ok(()));
        }

        #[test]
        fn cross_context_and_host_dependencies_are_host_waits((homes, cmds) in world()) {
            let home = |r: ResourceId| homes[r.0];
            let s = schedule(&cmds, &home, &ctx).unwrap();
            for step in &s.steps {
                for w in &step.waits {
                    let other = s.steps[w.step()].queue;
                    let same_ctx = matches!((step.queue, other), (Queue::Device(a, _), Queue::Device(b, _)) if ctx(a) == ctx(b));
                    prop_assert_eq!(matches!(w, Wait::Event(_)), same_ctx);
                    prop_assert!(s.steps[w.step()].flush);
                }
            }
        }

        #[test]
        fn deterministic((homes, cmds) in world()) {
            let home = |r: ResourceId| homes[r.0];
            prop_assert_eq!(schedule(&cmds, &home, &ctx).unwrap(), schedule(&cmds, &home, &ctx).unwrap());
        }
    }

    #[test]
    fn unstaged_cross_context_access_is_rejected() {
        let homes = [
            Placement::Device(DeviceId(0)),
            Placement::Device(DeviceId(2)),
        ];
        let cmds = vec![Command {
            label: "bad".into(),
            instance: 0,
            placement: Placement::Device(DeviceId(0)),
            lane: 0,
            op: Op::Launch(crate::command::Launch {
                kernel: &K,
                defines: vec![],
                args: vec![Arg::Read(ResourceId(0)), Arg::Write(ResourceId(1))],
                global: [1, 1, 1],
                local: None,
            }),
        }];
        let home = |r: ResourceId| homes[r.0];
        assert!(matches!(
            schedule(&cmds, &home, &ctx),
            Err(ScheduleError::Unreachable { .. })
        ));
    }

    #[test]
    fn verify_catches_a_missing_wait() {
        let homes = [Placement::Device(DeviceId(0))];
        let launch = |a: Arg| {
            Op::Launch(crate::command::Launch {
                kernel: &K,
                defines: vec![],
                args: vec![a],
                global: [1, 1, 1],
                local: None,
            })
        };
        let cmds = vec![
            Command {
                label: "w".into(),
                instance: 0,
                placement: Placement::Device(DeviceId(0)),
                lane: 0,
                op: launch(Arg::Write(ResourceId(0))),
            },
            Command {
                label: "r".into(),
                instance: 1,
                placement: Placement::Device(DeviceId(1)),
                lane: 0,
                op: launch(Arg::Read(ResourceId(0))),
            },
        ];
        let home = |r: ResourceId| homes[r.0];
        let mut s = schedule(&cmds, &home, &ctx).unwrap();
        assert_eq!(s.steps[1].waits, vec![Wait::Event(0)]);
        assert_eq!(s.verify(&cmds), Ok(()));
        s.steps[1].waits.clear();
        assert!(s.verify(&cmds).is_err());
    }
}
