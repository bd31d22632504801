//! Traces and profiles: the Chrome trace-event JSON of a few simulated frames on two devices in
//! different contexts (so tiles are staged through the host), the typed events behind it, the
//! per-node profile, `DRR_TRACE`, and device clocks aligned to the host's on real OpenCL.

use crate::common::*;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;

use drr::engine::backend::sim::SimDevice;
use drr::engine::trace::{FrameRecords, QueueId};
use drr::engine::{Backend, Frame, Lane, Queue, Trace, TraceEvent, Wait, profile};
use drr::vocab::Drr;
use drr::{ConeBeam, Renderer};
use serde_json::Value;

/// Composite on the GPU: the CPU's tile crosses contexts (down to the host, up to the GPU);
/// the window runs on the host.
const GRAPH: &str = r#"(version: 1, nodes: {
    "split": Decompose(bricks_per_device: 1),
    "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0195)]),
    "march": RayMarch(model: Trilinear, step_voxels: 0.5),
    "sum": Composite(on: Index(0)),
    "film": GlobalFilter(ops: [Window16Auto], on: Host),
}, edges: [("split", "mu"), ("mu", "march"), ("march", "sum"), ("sum", "film")])"#;

fn view(angle: f64) -> drr::Projection {
    ConeBeam {
        dim: [24, 28],
        gantry_angle_deg: angle,
        ..ConeBeam::default()
    }
    .projection()
}

fn renderer<B: Backend>(exec: &drr::engine::Executor<B>, graph: &str) -> Renderer<B> {
    // Equal ranks: every device gets a brick whatever the calibration says of their speeds.
    let weights = vec![1.0; exec.devices().len()];
    let setup = drr::Setup {
        max_detector: [24, 28],
        weights: Some(weights),
        ..drr::Setup::default()
    };
    Renderer::with(
        exec,
        Arc::new(drr::parse_graph("trace", graph).unwrap()),
        Arc::new(drr::phantom::thorax([24, 24, 20])),
        setup,
    )
    .unwrap()
}

fn two_contexts() -> drr::engine::Executor<drr::engine::backend::sim::SimBackend> {
    drr::open_simulated(vec![
        SimDevice::gpu("sim gpu").context(0),
        SimDevice::cpu("sim cpu").context(1),
    ])
}

fn frames<B: Backend>(r: &mut Renderer<B>, n: usize) -> Vec<Frame<Drr>> {
    (0..n)
        .map(|k| r.render_frame(&view(30.0 * k as f64)).unwrap().1)
        .collect()
}

fn events_with<'a>(json: &'a Value, ph: &str) -> Vec<&'a Value> {
    json["traceEvents"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["ph"] == ph)
        .collect()
}

fn meta_names(json: &Value, what: &str) -> BTreeMap<(u64, u64), String> {
    events_with(json, "M")
        .into_iter()
        .filter(|e| e["name"] == what)
        .map(|e| {
            (
                (e["pid"].as_u64().unwrap(), e["tid"].as_u64().unwrap_or(0)),
                e["args"]["name"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

#[test]
fn chrome_trace_describes_every_command_wait_and_frame() {
    let exec = two_contexts();
    let mut r = renderer(&exec, GRAPH);
    let frames = frames(&mut r, 3);
    let mut trace = Trace::for_session(r.session());
    for f in &frames {
        trace.push_frame(f);
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.json");
    drr::output::write_atomic(&path, &trace.to_chrome_bytes().unwrap()).unwrap();
    let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(names.len(), 1, "no temporary file left behind");
    let json: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();

    // One process per device plus the host.
    let procs = meta_names(&json, "process_name");
    assert_eq!(procs.len(), 3, "{procs:?}");
    assert_eq!(procs[&(1, 0)], "host");
    assert!(procs[&(2, 0)].starts_with("gpu0: sim gpu"), "{procs:?}");
    assert!(procs[&(3, 0)].starts_with("cpu1: sim cpu"), "{procs:?}");

    // A thread per queue: compute and transfer on each device; the host queue and the frames.
    let threads = meta_names(&json, "thread_name");
    let mut by_pid: BTreeMap<u64, BTreeSet<&str>> = BTreeMap::new();
    for ((pid, _), name) in &threads {
        by_pid.entry(*pid).or_default().insert(name.as_str());
    }
    assert_eq!(by_pid[&1], BTreeSet::from(["frames", "host"]));
    for pid in [2, 3] {
        assert_eq!(by_pid[&pid], BTreeSet::from(["compute", "transfer"]));
    }
    let tids: BTreeSet<u64> = threads.keys().map(|k| k.1).collect();
    assert_eq!(tids.len(), threads.len(), "thread ids are unique");

    // One complete event per command, named by its instance label.
    let complete = events_with(&json, "X");
    let (marks, commands): (Vec<&Value>, Vec<&Value>) =
        complete.iter().partition(|e| e["cat"] == "frame");
    let records: Vec<_> = frames.iter().flat_map(|f| &f.records).collect();
    assert_eq!(commands.len(), records.len());
    let mut a: Vec<String> = commands
        .iter()
        .map(|e| e["name"].as_str().unwrap().to_string())
        .collect();
    let mut b: Vec<String> = records.iter().map(|r| r.label.clone()).collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
    for e in &commands {
        let args = &e["args"];
        for key in [
            "frame",
            "step",
            "bytes",
            "what",
            "host_enqueue_ns",
            "host_done_ns",
        ] {
            assert!(!args[key].is_null(), "{key} missing in {e}");
        }
        if e["pid"] != 1 {
            for key in [
                "queued_ns",
                "submit_ns",
                "start_ns",
                "end_ns",
                "clock_offset_ns",
            ] {
                assert!(args[key].is_u64() || args[key].is_i64(), "{key} in {e}");
            }
        }
    }
    assert!(
        commands
            .iter()
            .any(|e| e["name"] == "march[0]" && e["args"]["kernel"].is_string()),
        "kernels are named"
    );

    // Frame markers: a span per frame on the host's frames thread.
    assert_eq!(marks.len(), frames.len());
    for (k, (m, f)) in marks.iter().zip(&frames).enumerate() {
        assert_eq!(m["pid"], 1);
        assert_eq!(m["name"], format!("frame {k}"));
        assert!((m["ts"].as_f64().unwrap() - f.started_ns as f64 / 1e3).abs() < 1e-6);
    }

    // A flow (start and finish with one id) for every wait, each end on its command's thread.
    let thread_of: HashMap<(u64, u64), (u64, u64)> = commands
        .iter()
        .map(|e| {
            (
                (
                    e["args"]["frame"].as_u64().unwrap(),
                    e["args"]["step"].as_u64().unwrap(),
                ),
                (e["pid"].as_u64().unwrap(), e["tid"].as_u64().unwrap()),
            )
        })
        .collect();
    let starts = events_with(&json, "s");
    let finishes = events_with(&json, "f");
    let waits: usize = records.iter().map(|r| r.waits.len()).sum();
    assert!(waits > 0);
    assert_eq!(starts.len(), waits);
    assert_eq!(finishes.len(), waits);
    let ids: BTreeSet<u64> = starts.iter().map(|e| e["id"].as_u64().unwrap()).collect();
    assert_eq!(ids.len(), waits, "flow ids are unique");
    let mut flows: Vec<((u64, u64), (u64, u64))> = Vec::new();
    for s in &starts {
        let f = finishes.iter().find(|f| f["id"] == s["id"]).unwrap();
        assert_eq!(f["bp"], "e");
        let at = |e: &Value| (e["pid"].as_u64().unwrap(), e["tid"].as_u64().unwrap());
        flows.push((at(s), at(f)));
    }
    let mut expected: Vec<((u64, u64), (u64, u64))> = Vec::new();
    for (k, f) in frames.iter().enumerate() {
        for r in &f.records {
            for w in &r.waits {
                expected.push((
                    thread_of[&(k as u64, w.step() as u64)],
                    thread_of[&(k as u64, r.step as u64)],
                ));
            }
        }
    }
    flows.sort();
    expected.sort();
    assert_eq!(flows, expected);
    assert!(
        flows.iter().all(|(a, b)| a != b),
        "every wait crosses queues"
    );
    // Staging through the host: an upload on the GPU waits (blocking) for the CPU's download.
    let first = &frames[0].records;
    let on = |j: usize, dev: usize| matches!(first[j].queue, Queue::Device(d, _) if d.0 == dev);
    assert!(
        first.iter().any(|r| {
            matches!(r.queue, Queue::Device(d, Lane::Transfer) if d.0 == 0)
                && r.waits
                    .iter()
                    .any(|w| matches!(w, Wait::Host(j) if on(*j, 1)))
        }),
        "no cross-context staging in the plan"
    );

    // Per thread: non-negative, monotonic, and not overlapping (in-order queues).
    let mut per_thread: BTreeMap<(u64, u64), Vec<(f64, f64)>> = BTreeMap::new();
    for e in &complete {
        per_thread
            .entry((e["pid"].as_u64().unwrap(), e["tid"].as_u64().unwrap()))
            .or_default()
            .push((e["ts"].as_f64().unwrap(), e["dur"].as_f64().unwrap()));
    }
    for (t, spans) in &per_thread {
        for (i, &(ts, dur)) in spans.iter().enumerate() {
            assert!(ts >= 0.0 && dur >= 0.0, "{t:?}: {ts} {dur}");
            if i > 0 {
                let (pts, pdur) = spans[i - 1];
                assert!(ts >= pts, "{t:?}: {ts} after {pts}");
                assert!(ts + 1e-6 >= pts + pdur, "{t:?}: {ts} overlaps {pts}+{pdur}");
            }
        }
    }

    // The clock is said to be virtual, with the method and offsets per frame and device.
    let other = &json["otherData"];
    assert_eq!(other["backend"], "simulated");
    assert_eq!(other["device_clock"], "Virtual");
    assert!(
        other["device_clock_note"]
            .as_str()
            .unwrap()
            .contains("virtual")
    );
    assert!(other["clock_alignment"]["method"].is_string());
    assert_eq!(
        other["clock_alignment"]["offsets"]
            .as_array()
            .unwrap()
            .len(),
        frames.len() * 2
    );
}

#[test]
fn typed_events_describe_once_and_refer_by_id() {
    let exec = two_contexts();
    let mut r = renderer(&exec, GRAPH);
    let frames = frames(&mut r, 2);
    let mut trace = Trace::for_session(r.session());
    for f in &frames {
        trace.push_frame(f);
    }
    assert_eq!(trace.frames(), 2);
    let mut queues: HashMap<QueueId, Queue> = HashMap::new();
    let mut instances: HashMap<usize, String> = HashMap::new();
    let mut commands = 0;
    assert!(matches!(trace.events()[0], TraceEvent::Begin { .. }));
    for e in trace.events() {
        match e {
            TraceEvent::Queue { id, queue, .. } => {
                assert!(
                    queues.insert(*id, *queue).is_none(),
                    "queue described twice"
                );
            }
            TraceEvent::Instance {
                id, label, node, ..
            } => {
                assert!(instances.insert(*id, label.clone()).is_none());
                let part_index = node
                    .split('[')
                    .skip(1)
                    .any(|s| s.starts_with(|c: char| c.is_ascii_digit()));
                assert!(!part_index, "{node} keeps a part index");
            }
            TraceEvent::Command {
                frame,
                step,
                instance,
                queue,
                start_ns,
                end_ns,
                ..
            } => {
                let rec = &frames[*frame as usize].records[*step];
                assert_eq!(instances[instance], rec.label, "described before use");
                assert_eq!(queues[queue], rec.queue, "described before use");
                assert!(start_ns <= end_ns);
                commands += 1;
            }
            _ => {}
        }
    }
    assert_eq!(
        commands,
        frames.iter().map(|f| f.records.len()).sum::<usize>()
    );
    assert_eq!(instances.len(), r.plan().instances.len());
    assert_eq!(queues.len(), 1 + 2 * 2, "host + two lanes per device");
    // The typed events serialise too.
    serde_json::to_string(trace.events()).unwrap();
}

#[test]
fn profile_shares_sum_to_one_per_device() {
    let exec = two_contexts();
    let mut r = renderer(&exec, GRAPH);
    let frames = frames(&mut r, 3);
    let list: Vec<FrameRecords> = frames.iter().map(FrameRecords::from).collect();
    let p = profile(r.plan(), &list);
    assert_eq!(p.frames, 3);
    let devices: BTreeSet<&str> = p.rows.iter().map(|r| r.device.as_str()).collect();
    assert_eq!(devices, BTreeSet::from(["cpu1", "gpu0", "host"]));
    for d in &p.devices {
        let sum: f64 = p
            .rows
            .iter()
            .filter(|r| r.placement == d.placement)
            .map(|r| r.share)
            .sum();
        assert!(
            (sum - 1.0).abs() <= 1e-9,
            "{}: shares sum to {sum}",
            d.device
        );
        assert!(d.busy_ns <= d.work_ns);
    }
    // Parts are grouped: one march row per device, each frame's rays uploaded and one march;
    // gpu0's tile is added on gpu0, so its march also picks its witness pixels and reads them
    // back (guard.rs).
    let march: Vec<_> = p.rows.iter().filter(|r| r.node == "march").collect();
    assert_eq!(march.len(), 2, "{p}");
    let commands = |d: &str| march.iter().find(|r| r.device == d).map(|r| r.commands);
    assert_eq!(commands("cpu1"), Some(3 * 2), "{p}");
    assert_eq!(commands("gpu0"), Some(3 * 4), "{p}");
    assert!(p.critical_path_ns > 0.0);
    assert!(p.critical_path.last().is_some_and(|l| l == "film"), "{p}");
    let table = p.to_string();
    assert!(
        table.contains("march") && table.contains("share"),
        "{table}"
    );
}

#[test]
fn drr_trace_env_writes_every_frame() {
    // Renderers read DRR_TRACE when built: set here, it would reach the renderers of the tests
    // beside this one, so this one runs alone in a process of its own.
    if !in_child!(&[]) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("env.json");
    let exec = two_contexts();
    let graph = Arc::new(drr::parse_graph("trace", GRAPH).unwrap());
    let mut r = {
        // SAFETY: this process runs this test alone, and no other thread reads the environment.
        unsafe { std::env::set_var("DRR_TRACE", &path) };
        let r = Renderer::new(
            &exec,
            graph,
            Arc::new(drr::phantom::thorax([24, 24, 20])),
            [24, 28],
        );
        unsafe { std::env::remove_var("DRR_TRACE") };
        r.unwrap()
    };
    let count = |path: &std::path::Path| {
        let json: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        events_with(&json, "X")
            .iter()
            .filter(|e| e["cat"] == "frame")
            .count()
    };
    frames(&mut r, 2);
    assert_eq!(r.flush_trace().unwrap().as_deref(), Some(path.as_path()));
    assert_eq!(count(&path), 2);
    frames(&mut r, 1);
    drop(r);
    assert_eq!(count(&path), 3, "dropping the renderer writes the rest");

    // Without the variable nothing is traced.
    let r = renderer(&exec, GRAPH);
    assert_eq!(r.flush_trace().unwrap(), None);
}

#[test]
fn opencl_device_times_are_aligned_to_the_host_clock() {
    let Some(exec) = opencl() else { return };
    let mut r = renderer(&exec, drr::DEFAULT_GRAPH);
    let frames = frames(&mut r, 3);
    let mut trace = Trace::for_session(r.session());
    for f in &frames {
        trace.push_frame(f);
    }
    let mut device_commands = 0;
    for e in trace.events() {
        match e {
            TraceEvent::Begin { clock, .. } => {
                assert_eq!(*clock, drr::engine::trace::DeviceClock::Profiling)
            }
            TraceEvent::ClockOffset(o) => {
                let wall = frames[o.frame as usize].wall_ns;
                let bound = o.error_bound_ns.expect("consistent bounds on a real clock");
                assert!(
                    bound <= wall,
                    "offset uncertain by {bound} ns in a {wall} ns frame"
                );
            }
            TraceEvent::Command {
                frame,
                start_ns,
                end_ns,
                device: Some(_),
                ..
            } => {
                let f = &frames[*frame as usize];
                // `started_ns` is read just before the frame's stopwatch starts: allow that gap.
                let (lo, hi) = (f.started_ns, f.started_ns + f.wall_ns + 50_000);
                assert!(
                    lo <= *start_ns && start_ns <= end_ns && *end_ns <= hi,
                    "frame {frame}: [{start_ns}, {end_ns}] outside [{lo}, {hi}]"
                );
                device_commands += 1;
            }
            _ => {}
        }
    }
    assert!(device_commands >= 3, "one march per frame at least");
    let json = trace.to_chrome_json();
    assert_eq!(json["otherData"]["device_clock"], "Profiling");
}

/// The setup's spans: (instance label, node kind) of every command the Chrome trace puts in
/// the setup, each on a device's compute or transfer thread or the host's.
fn setup_spans(json: &Value) -> Vec<(String, String)> {
    let threads = meta_names(json, "thread_name");
    events_with(json, "X")
        .into_iter()
        .filter(|e| e["args"]["phase"] == "setup")
        .map(|e| {
            let at = (e["pid"].as_u64().unwrap(), e["tid"].as_u64().unwrap());
            let thread = threads[&at].as_str();
            assert!(
                ["compute", "transfer", "host"].contains(&thread),
                "{e} on {thread}"
            );
            assert!(
                e["args"]["setup"].is_u64() && e["args"]["frame"].is_null(),
                "{e}"
            );
            let kind = e["args"]["kind"].as_str().unwrap().to_string();
            (e["name"].as_str().unwrap().to_string(), kind)
        })
        .collect()
}

/// The setup as a trace and a profile show it: a span before the first frame on the host's
/// frames thread, then its commands on the queues they ran on, each span naming its node kind.
fn check_setup<B: Backend>(r: &Renderer<B>, frames: &[Frame<Drr>], json: &Value) {
    let session = r.session();
    assert!(!session.setup_records.is_empty());
    let marks: Vec<&Value> = events_with(json, "X")
        .into_iter()
        .filter(|e| e["cat"] == "setup")
        .collect();
    assert_eq!(marks.len(), 1);
    let (ts, dur) = (
        marks[0]["ts"].as_f64().unwrap(),
        marks[0]["dur"].as_f64().unwrap(),
    );
    assert_eq!(
        (marks[0]["pid"].as_u64(), marks[0]["tid"].as_u64()),
        (Some(1), Some(1))
    );
    assert!(
        ts + dur <= frames[0].started_ns as f64 / 1e3 + 1e-6,
        "setup before frame 0"
    );
    let spans = setup_spans(json);
    assert_eq!(spans.len(), session.setup_records.len());
    let kind_of = |label: &str| {
        let i = r
            .plan()
            .instances
            .iter()
            .find(|i| i.label == label)
            .unwrap();
        i.node_kind
    };
    for (label, kind) in &spans {
        assert_eq!(kind, kind_of(label), "{label}");
    }
    // The brick uploads and the occupancy's distance passes are setup work (where only CPUs
    // render, the HU conversion runs in the upload: vocab/stored.rs).
    let kinds: BTreeSet<&str> = spans.iter().map(|(_, k)| k.as_str()).collect();
    assert!(
        kinds.contains("Decompose") && kinds.contains("RayMarch"),
        "{kinds:?}"
    );
    // Frame spans name their node kind too.
    let sum = events_with(json, "X")
        .into_iter()
        .find(|e| e["name"] == "sum" && e["args"]["frame"] == 0)
        .expect("the composite in frame 0");
    assert_eq!(sum["args"]["kind"], "Composite");

    // The profile has the setup: every command, each device's shares summing to one.
    let list: Vec<FrameRecords> = frames.iter().map(FrameRecords::from).collect();
    let p = profile(r.plan(), &list).with_setup(r.plan(), FrameRecords::setup_of(session));
    let setup = p.setup.as_ref().unwrap();
    assert_eq!(setup.commands, session.setup_records.len());
    assert_eq!(setup.wall_ns, session.setup_wall_ns);
    let counted: usize = setup.rows.iter().map(|r| r.commands).sum();
    assert_eq!(counted, setup.commands);
    for d in setup.rows.iter().map(|r| &r.device) {
        let sum: f64 = setup
            .rows
            .iter()
            .filter(|r| &r.device == d)
            .map(|r| r.share)
            .sum();
        assert!((sum - 1.0).abs() <= 1e-9, "{d}: {sum}");
    }
    // The upload (with the HU conversion, on CPUs: vocab/stored.rs) and the march's passes.
    for node in ["split", "march"] {
        assert!(setup.rows.iter().any(|r| r.node == node), "{node}: {p}");
    }
    let table = p.to_string();
    assert!(
        table.contains("\nsetup: ") && table.contains(" split "),
        "{table}"
    );
}

#[test]
fn a_trace_of_a_render_starts_with_its_setup() {
    let exec = two_contexts();
    let mut r = renderer(&exec, GRAPH);
    let frames = frames(&mut r, 2);
    let mut trace = Trace::with_setup(r.session());
    for f in &frames {
        trace.push_frame(f);
    }
    let setups = trace
        .events()
        .iter()
        .filter(|e| matches!(e, TraceEvent::Setup { .. }))
        .count();
    assert_eq!(setups, 1);
    for e in trace.events() {
        if let TraceEvent::Instance { id, kind, .. } = e {
            assert_eq!(kind, r.plan().instances[*id].node_kind);
        }
    }
    let json = trace.to_chrome_json();
    check_setup(&r, &frames, &json);
    // The simulated backend compiles nothing.
    assert!(events_with(&json, "X").iter().all(|e| e["cat"] != "build"));
}

#[test]
fn an_opencl_trace_has_the_setup_and_the_kernel_builds() {
    let Some(exec) = opencl() else { return };
    let mut r = renderer(&exec, drr::DEFAULT_GRAPH);
    let frames = frames(&mut r, 2);
    let json = {
        let mut trace = Trace::with_setup(r.session());
        for f in &frames {
            trace.push_frame(f);
        }
        trace.to_chrome_json()
    };
    check_setup(&r, &frames, &json);
    // Every program this backend built, on its device's builds thread.
    let builds = exec.backend().builds();
    let spans: Vec<&Value> = events_with(&json, "X")
        .into_iter()
        .filter(|e| e["cat"] == "build")
        .collect();
    assert_eq!(spans.len(), builds.len());
    let threads = meta_names(&json, "thread_name");
    let programs: BTreeSet<&str> = spans
        .iter()
        .map(|e| {
            let at = (e["pid"].as_u64().unwrap(), e["tid"].as_u64().unwrap());
            assert_eq!(threads[&at], "builds");
            e["args"]["program"].as_str().unwrap()
        })
        .collect();
    assert!(
        // (filters.cl is not built: on CPUs the HU conversion runs on the host.)
        programs.contains("march.cl") && programs.contains("composite.cl"),
        "{programs:?}"
    );
}

/// `drr render --profile -v` prints the setup's rows and what each kernel build took.
#[test]
fn the_command_line_profiles_the_setup_and_says_what_it_built() {
    if opencl().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_drr"))
        .current_dir(dir.path())
        .env_remove("DRR_TRACE")
        .args(["render", "--phantom", "32 32 24", "--dim", "16 20"])
        .args(["-o", "v.npy", "--profile", "--verbose", "--trace", "t.json"])
        .output()
        .unwrap();
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains("\nsetup: ") && out.contains(" split ") && out.contains(" march "),
        "{out}"
    );
    assert!(err.contains("drr: built march.cl on "), "{err}");
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("t.json")).unwrap()).unwrap();
    assert!(!setup_spans(&json).is_empty());
}
