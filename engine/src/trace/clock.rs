//! Device clocks onto the host's: what a device's timestamps measure, and each device's offset
//! per frame, estimated from the commands' host and device stamps (see [`ClockOffset`]).

use serde::Serialize;

use super::Phase;
#[cfg(test)]
use crate::backend::DeviceTiming;
use crate::device::{DeviceId, Queue};
use crate::exec::CommandRecord;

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
    pub phase: Phase,
    /// The frame's number, or the setup's.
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

/// Each device's clock offset in one frame or setup (see [`ClockOffset`]).
pub fn clock_offsets(phase: Phase, frame: u64, records: &[CommandRecord]) -> Vec<ClockOffset> {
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
            phase,
            frame,
            device,
            offset_ns: lower.clamp(i64::MIN as i128, i64::MAX as i128) as i64,
            error_bound_ns: u64::try_from(upper - lower).ok(),
            samples,
        })
        .collect()
}

/// A record's span in the host clock, given its device's offset.
pub(super) fn host_span(r: &CommandRecord, offsets: &[ClockOffset]) -> (u64, u64) {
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

/// A record for the tests here and in `profile.rs`: `h` the host stamps, `dev` the device's
/// start and end.
#[cfg(test)]
pub(super) fn test_record(
    step: usize,
    queue: Queue,
    h: (u64, u64),
    dev: Option<(u64, u64)>,
) -> CommandRecord {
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

#[cfg(test)]
mod tests {
    use super::test_record as rec;
    use super::*;
    use crate::device::Lane;

    #[test]
    fn offsets_bracket_the_true_offset() {
        // Device clock = host clock + 10000; the driver stamps `queued` 3 ns (first command)
        // and 7 ns (second) after the host's stamp; completion is seen 20 and 4 ns after `end`.
        let q = Queue::Device(DeviceId(0), Lane::Compute(0));
        let a = rec(0, q, (100, 170), Some((10_108, 10_150)));
        let b = rec(1, q, (200, 264), Some((10_212, 10_260)));
        let o = clock_offsets(Phase::Frame, 0, &[a, b.clone()]);
        assert_eq!(o.len(), 1);
        assert_eq!(o[0].offset_ns, -10_000 - 3, "the tightest lower bound");
        assert_eq!(o[0].error_bound_ns, Some(4 + 3));
        assert_eq!(o[0].samples, 2);
        let (s, e) = host_span(&b, &o);
        assert!(s >= b.host_enqueue_ns && e <= b.host_done_ns);
    }
}
