//! The Chrome trace-event JSON of typed events, which Perfetto (ui.perfetto.dev) and
//! chrome://tracing open: one process per device plus one for the host, one thread per command
//! queue, one complete event per command, flow arrows for cross-queue waits, a span per frame.

use std::collections::HashMap;

use serde_json::{Value, json};

use std::collections::HashSet;

use super::Phase;
use super::clock::{ALIGNMENT_METHOD, DeviceClock};
use super::events::{DependencyKind, QueueId, TraceEvent, kernel_name};
use crate::device::{DeviceId, Queue};

const HOST_PID: u64 = 1;
/// The host's thread of setup and frame spans.
const FRAMES_TID: u64 = 1;
/// Device `d`'s thread of program builds is this plus `d` (queues take 2, 3, ...).
const BUILDS_TID: u64 = 1 << 20;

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

/// Chrome trace-event JSON from typed events; the inverse view of
/// [`Trace::push_records`](super::Trace::push_records).
pub fn chrome_json(events: &[TraceEvent]) -> Value {
    let mut out: Vec<Value> = Vec::new();
    let mut other = serde_json::Map::new();
    let mut offsets: Vec<Value> = Vec::new();
    // Chrome thread ids are global: the frames thread is 1, queue k is k + 2.
    let mut queues: HashMap<QueueId, (u64, u64, Queue)> = HashMap::new();
    let mut instances: HashMap<usize, (&str, &str, &str)> = HashMap::new();
    let mut commands: HashMap<(Phase, u64, usize), (u64, u64, f64)> = HashMap::new();
    let mut frame_offsets: HashMap<(Phase, u64, DeviceId), i64> = HashMap::new();
    let mut build_threads: HashSet<DeviceId> = HashSet::new();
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
                id,
                label,
                node,
                kind,
                ..
            } => {
                instances.insert(*id, (label.as_str(), node.as_str(), kind.as_str()));
            }
            TraceEvent::Setup {
                setup,
                start_ns,
                wall_ns,
                commands,
            } => out.push(json!({
                "ph": "X", "cat": "setup",
                "name": if *setup == 0 { "setup".to_string() } else { format!("setup {setup}") },
                "pid": HOST_PID, "tid": FRAMES_TID, "ts": us(*start_ns), "dur": us(*wall_ns),
                "args": {"setup": setup, "commands": commands, "wall_ns": wall_ns},
            })),
            TraceEvent::Build {
                device,
                program,
                options,
                start_ns,
                wall_ns,
                log,
            } => {
                let (pid, tid) = (2 + device.0 as u64, BUILDS_TID + device.0 as u64);
                if build_threads.insert(*device) {
                    out.push(meta(
                        "thread_name",
                        pid,
                        Some(tid),
                        json!({"name": "builds"}),
                    ));
                    out.push(meta(
                        "thread_sort_index",
                        pid,
                        Some(tid),
                        json!({"sort_index": tid}),
                    ));
                }
                out.push(json!({
                    "ph": "X", "cat": "build", "name": format!("build {program}"),
                    "pid": pid, "tid": tid, "ts": us(*start_ns), "dur": us(*wall_ns),
                    "args": {"program": program, "options": options, "wall_ns": wall_ns,
                        "log": log},
                }));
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
                frame_offsets.insert((o.phase, o.frame, o.device), o.offset_ns);
                offsets.push(json!(o));
            }
            TraceEvent::Command {
                phase,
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
                let (label, node, kind) =
                    instances.get(instance).copied().unwrap_or(("?", "?", "?"));
                let kernel = kernel_name(what);
                let cat = match (pid, kernel) {
                    (HOST_PID, _) => "host",
                    (_, Some(_)) => "kernel",
                    (_, None) => "transfer",
                };
                let mut args = json!({
                    "step": step, "instance": instance, "node": node, "kind": kind,
                    "what": what, "bytes": bytes,
                    "host_enqueue_ns": host_enqueue_ns, "host_done_ns": host_done_ns,
                });
                match phase {
                    Phase::Frame => args["frame"] = json!(frame),
                    Phase::Setup => {
                        args["phase"] = json!("setup");
                        args["setup"] = json!(frame);
                    }
                }
                if let Some(k) = kernel {
                    args["kernel"] = json!(k);
                }
                if let Some(t) = device {
                    args["queued_ns"] = json!(t.queued_ns);
                    args["submit_ns"] = json!(t.submit_ns);
                    args["start_ns"] = json!(t.start_ns);
                    args["end_ns"] = json!(t.end_ns);
                    if let Queue::Device(d, _) = q {
                        if let Some(o) = frame_offsets.get(&(*phase, *frame, d)) {
                            args["clock_offset_ns"] = json!(o);
                        }
                    }
                }
                let ts = us(*start_ns);
                let dur = us(end_ns - start_ns);
                commands.insert((*phase, *frame, *step), (pid, tid, ts + dur / 2.0));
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
            phase,
            frame,
            from_step,
            to_step,
            kind,
        } = e
        else {
            continue;
        };
        let (Some(&(fp, ft, fts)), Some(&(tp, tt, tts))) = (
            commands.get(&(*phase, *frame, *from_step)),
            commands.get(&(*phase, *frame, *to_step)),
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
