//! Random graphs of a toy vocabulary (no X-rays) run through Plan -> Schedule -> Executor on
//! the simulated backend with devices in several contexts: every result must equal what a
//! sequential interpretation gives, whatever the placement, and faults must cancel successors
//! and name the failing instance and device.

#![allow(clippy::result_large_err)]

use std::sync::Arc;

use drr_engine::backend::sim::{Fault, SimBackend, SimDevice};
use drr_engine::node::{DeviceSelector, PlacementRequest, Split};
use drr_engine::{
    Arg, CpuLaunch, Describe, DescribeCtx, Executor, Graph, HostBytes, KernelDef, MemDesc, Node,
    NodeError, Part, Plan, Port, PortKind, ProgramSource, RecordCtx, RunError, Session, SplitCtx,
    Stage, port,
};
use proptest::prelude::*;
use serde::Deserialize;

const N: usize = 16; // values per part

static SRC: ProgramSource = ProgramSource {
    file: "toy.cl",
    text: "",
};
fn add_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let k = l.f32(1)?;
    l.take_f32(0)?.iter_mut().for_each(|v| *v += k);
    Ok(())
}
fn scale_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let k = l.f32(1)?;
    l.take_f32(0)?.iter_mut().for_each(|v| *v *= k);
    Ok(())
}
fn accumulate_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let src = l.take_f32(1)?;
    for (d, s) in l.take_f32(0)?.iter_mut().zip(src.iter()) {
        *d += *s;
    }
    Ok(())
}
fn zero_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    l.take_f32(0)?.iter_mut().for_each(|v| *v = 0.0);
    Ok(())
}
static ADD: KernelDef = KernelDef {
    program: &SRC,
    entry: "add",
    cpu: add_cpu,
};
static SCALE: KernelDef = KernelDef {
    program: &SRC,
    entry: "scale",
    cpu: scale_cpu,
};
static ACC: KernelDef = KernelDef {
    program: &SRC,
    entry: "accumulate",
    cpu: accumulate_cpu,
};
static ZERO: KernelDef = KernelDef {
    program: &SRC,
    entry: "zero",
    cpu: zero_cpu,
};

#[derive(Deserialize)]
enum Toy {
    Split {
        per_device: usize,
    },
    Add {
        k: f32,
    },
    ToTile,
    Gather {
        on: Option<usize>,
    },
    Scale {
        s: f32,
        on: Option<usize>,
    },
    /// The sum of its input over every frame so far: state carried from frame to frame.
    Running,
}

fn on(o: &Option<usize>) -> PlacementRequest {
    match o {
        None => PlacementRequest::Host,
        Some(i) => PlacementRequest::Device(DeviceSelector::Index(*i)),
    }
}

impl Node for Toy {
    type V = ();

    fn kind(&self) -> &'static str {
        match self {
            Toy::Split { .. } => "Split",
            Toy::Add { .. } => "Add",
            Toy::ToTile => "ToTile",
            Toy::Gather { .. } => "Gather",
            Toy::Scale { .. } => "Scale",
            Toy::Running => "Running",
        }
    }
    fn inputs(&self) -> &'static [Port] {
        const B: &[Port] = &[port("in", PortKind::Brick)];
        const T: &[Port] = &[port("in", PortKind::Tile)];
        const I: &[Port] = &[port("in", PortKind::Image)];
        match self {
            Toy::Split { .. } => &[],
            Toy::Add { .. } | Toy::ToTile => B,
            Toy::Gather { .. } => T,
            Toy::Scale { .. } | Toy::Running => I,
        }
    }
    fn outputs(&self) -> &'static [Port] {
        const B: &[Port] = &[port("out", PortKind::Brick)];
        const T: &[Port] = &[port("out", PortKind::Tile)];
        const I: &[Port] = &[port("out", PortKind::Image)];
        match self {
            Toy::Split { .. } | Toy::Add { .. } => B,
            Toy::ToTile => T,
            Toy::Gather { .. } | Toy::Scale { .. } | Toy::Running => I,
        }
    }
    fn placement(&self) -> PlacementRequest {
        match self {
            Toy::Gather { on: o } | Toy::Scale { on: o, .. } => on(o),
            _ => PlacementRequest::Host,
        }
    }
    fn split(&self, ctx: &SplitCtx<'_, ()>) -> Result<Split<()>, NodeError> {
        let Toy::Split { per_device } = self else {
            unreachable!()
        };
        let parts = (0..ctx.devices.len() * per_device)
            .map(|i| Part {
                device: ctx.devices[i / per_device].id,
                info: (),
                summary: format!("part {i}"),
            })
            .collect();
        Ok(Split {
            parts,
            stream_slots: None,
            fallback: None,
        })
    }
    fn describe(&self, _ctx: &DescribeCtx<'_, ()>) -> Result<Describe<()>, NodeError> {
        let stage = match self {
            Toy::Split { .. } | Toy::Add { .. } => Stage::Setup,
            _ => Stage::Frame,
        };
        Ok(Describe {
            outputs: vec![(MemDesc::buffer_f32(N), stage)],
            ..Describe::default()
        })
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, ()>) -> Result<(), NodeError> {
        match self {
            Toy::Split { .. } => {
                let i = ctx.part_index().expect("a split instance has a part");
                let v = vec![(i + 1) as f32; N];
                ctx.upload(
                    ctx.output(0),
                    HostBytes::from_vec(bytemuck::cast_slice(&v).to_vec()),
                );
            }
            Toy::Add { k } => {
                ctx.copy(ctx.input(0), ctx.output(0), N * 4);
                ctx.launch(
                    &ADD,
                    vec![],
                    vec![Arg::ReadWrite(ctx.output(0)), Arg::F32(*k)],
                    [N, 1, 1],
                    None,
                );
            }
            _ => {}
        }
        Ok(())
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, ()>) -> Result<(), NodeError> {
        match self {
            Toy::ToTile => ctx.copy(ctx.input(0), ctx.output(0), N * 4),
            Toy::Gather { .. } => {
                let out = ctx.output(0);
                ctx.launch(&ZERO, vec![], vec![Arg::Write(out)], [N, 1, 1], None);
                for &t in ctx.inputs(0) {
                    ctx.launch(
                        &ACC,
                        vec![],
                        vec![Arg::ReadWrite(out), Arg::Read(t)],
                        [N, 1, 1],
                        None,
                    );
                }
                ctx.set_meta(out, N * 4, ());
            }
            Toy::Running => {
                let out = ctx.output(0);
                ctx.launch(
                    &ACC,
                    vec![],
                    vec![Arg::ReadWrite(out), Arg::Read(ctx.input(0))],
                    [N, 1, 1],
                    None,
                );
                ctx.set_meta(out, N * 4, ());
            }
            Toy::Scale { s, .. } => {
                ctx.copy(ctx.input(0), ctx.output(0), N * 4);
                ctx.launch(
                    &SCALE,
                    vec![],
                    vec![Arg::ReadWrite(ctx.output(0)), Arg::F32(*s)],
                    [N, 1, 1],
                    None,
                );
            }
            _ => {}
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
struct Case {
    contexts: Vec<usize>,
    per_device: usize,
    adds: Vec<f32>,
    gather_on: Option<usize>,
    scales: Vec<(f32, Option<usize>)>,
}

fn case() -> impl Strategy<Value = Case> {
    (prop::collection::vec(0usize..3, 1..5), 1usize..4).prop_flat_map(|(contexts, per_device)| {
        let nd = contexts.len();
        let place = prop::option::of(0..nd);
        (
            Just(contexts),
            Just(per_device),
            prop::collection::vec(-3i32..4, 0..4)
                .prop_map(|v| v.into_iter().map(|k| k as f32).collect()),
            place.clone(),
            prop::collection::vec(((1i32..4).prop_map(|s| s as f32), place), 0..3),
        )
            .prop_map(|(contexts, per_device, adds, gather_on, scales)| Case {
                contexts,
                per_device,
                adds,
                gather_on,
                scales,
            })
    })
}

fn graph_text(c: &Case) -> String {
    let mut nodes = vec![format!("\"split\": Split(per_device: {})", c.per_device)];
    let mut edges = Vec::new();
    let mut prev = "split".to_string();
    for (i, k) in c.adds.iter().enumerate() {
        nodes.push(format!("\"add{i}\": Add(k: {k})"));
        edges.push(format!("(\"{prev}\", \"add{i}\")"));
        prev = format!("add{i}");
    }
    let on = |o: &Option<usize>| o.map_or("None".to_string(), |i| format!("Some({i})"));
    nodes.push("\"tile\": ToTile".into());
    edges.push(format!("(\"{prev}\", \"tile\")"));
    nodes.push(format!("\"gather\": Gather(on: {})", on(&c.gather_on)));
    edges.push("(\"tile\", \"gather\")".into());
    prev = "gather".into();
    for (i, (s, o)) in c.scales.iter().enumerate() {
        nodes.push(format!("\"scale{i}\": Scale(s: {s}, on: {})", on(o)));
        edges.push(format!("(\"{prev}\", \"scale{i}\")"));
        prev = format!("scale{i}");
    }
    format!(
        "(version: 1, nodes: {{ {} }}, edges: [{}])",
        nodes.join(", "),
        edges.join(", ")
    )
}

fn backend(c: &Case) -> SimBackend {
    SimBackend::new(
        c.contexts
            .iter()
            .enumerate()
            .map(|(i, &ctx)| {
                if i % 2 == 0 {
                    SimDevice::gpu(&format!("g{i}"))
                } else {
                    SimDevice::cpu(&format!("c{i}"))
                }
                .context(ctx)
            })
            .collect(),
    )
}

fn session(exec: &Executor<SimBackend>, c: &Case) -> Result<Session<SimBackend, Toy>, RunError> {
    let graph = Arc::new(
        Graph::<Toy>::parse("random", &graph_text(c))
            .unwrap_or_else(|e| panic!("{e}\n{}", graph_text(c))),
    );
    let devices = exec.devices().to_vec();
    let plan = Plan::build(&graph, &devices, &vec![1.0; devices.len()], &()).unwrap();
    Session::new(exec, graph, plan, Arc::new(()))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn random_graphs_compute_the_sequential_result(c in case()) {
        let exec = Executor::new(backend(&c));
        let mut s = session(&exec, &c).unwrap();
        // Every cross-context or host/device edge is staged by an explicit stage instance.
        for inst in &s.plan().instances {
            for &r in inst.inputs.iter().flatten() {
                let home = s.plan().placement_of(r);
                let ctx = |p: drr_engine::Placement| p.device().map(|d| s.plan().device(d).unwrap().context);
                let ok = home == inst.placement || (home != drr_engine::Placement::Host && inst.placement != drr_engine::Placement::Host && ctx(home) == ctx(inst.placement))
                    || inst.kind == drr_engine::plan::InstanceKind::Stage;
                prop_assert!(ok, "{} reads {:?} unstaged", inst.label, r);
            }
        }
        let parts = c.contexts.len() * c.per_device;
        let sum_adds: f32 = c.adds.iter().sum();
        let expected: f32 = (1..=parts).map(|p| p as f32 + sum_adds).sum::<f32>() * c.scales.iter().map(|(s, _)| s).product::<f32>();
        for _ in 0..2 {
            let f = s.render(&()).unwrap();
            let v: &[f32] = bytemuck::cast_slice(&f.output.bytes()[..N * 4]);
            prop_assert!(v.iter().all(|x| *x == expected), "got {:?}, expected {expected}", &v[..4]);
        }
        // Three frames in flight (each beside the one before it, on second copies of what
        // frames write), taken in order: each the sequential result.
        for _ in 0..3 {
            s.submit(&()).unwrap();
        }
        prop_assert_eq!(s.in_flight(), 3);
        for k in 0..3 {
            let f = s.finish().unwrap().unwrap();
            prop_assert_eq!(f.overlapped, k > 0);
            let v: &[f32] = bytemuck::cast_slice(&f.output.bytes()[..N * 4]);
            prop_assert!(v.iter().all(|x| *x == expected), "frame {k} in flight: got {:?}, expected {expected}", &v[..4]);
        }
        prop_assert!(s.finish().is_none());
        prop_assert_eq!(s.overlap(), None);
    }
}

#[test]
fn frames_that_carry_state_do_not_overlap() {
    let c = Case {
        contexts: vec![0, 1],
        per_device: 2,
        adds: vec![],
        gather_on: Some(0),
        scales: vec![],
    };
    let text = graph_text(&c).replace(
        "}, edges: [",
        ", \"total\": Running }, edges: [(\"gather\", \"total\"), ",
    );
    let graph = Arc::new(Graph::<Toy>::parse("state", &text).unwrap());
    let exec = Executor::new(backend(&c));
    let devices = exec.devices().to_vec();
    let plan = Plan::build(&graph, &devices, &[1.0, 1.0], &()).unwrap();
    let mut s = Session::new(&exec, graph, plan, Arc::new(())).unwrap();
    // Parts hold 1..=4: a frame's gather is 10, the running total after k frames 10 k.
    for _ in 0..3 {
        s.submit(&()).unwrap();
    }
    for k in 1..=3 {
        let f = s.finish().unwrap().unwrap();
        assert!(!f.overlapped);
        let v: &[f32] = bytemuck::cast_slice(&f.output.bytes()[..N * 4]);
        assert!(
            v.iter().all(|x| *x == 10.0 * k as f32),
            "frame {k}: {:?}",
            &v[..4]
        );
    }
    let why = s.overlap().expect("a reason not to overlap");
    assert!(why.contains("before writing it"), "{why}");
}

fn faulty_case() -> Case {
    Case {
        contexts: vec![0, 0, 1],
        per_device: 2,
        adds: vec![1.0],
        gather_on: None,
        scales: vec![(2.0, Some(2))],
    }
}

#[test]
fn a_failing_kernel_cancels_its_successors_and_names_instance_and_device() {
    for late in [false, true] {
        let c = faulty_case();
        let b = backend(&c);
        b.inject(Fault::KernelFails {
            device: 2,
            entry: "scale".into(),
            late,
        });
        let exec = Executor::new(b);
        let mut s = session(&exec, &c).unwrap();
        let err = s.render(&()).err().expect("the frame must fail");
        let msg = err.to_string();
        assert!(
            msg.contains("scale0") && msg.contains("gpu2"),
            "late = {late}: {msg}"
        );
        assert!(
            !err.is_cancellation(),
            "the root cause is reported, not a cancellation: {msg}"
        );
    }
}

#[test]
fn a_failing_setup_kernel_fails_the_session() {
    let c = faulty_case();
    let b = backend(&c);
    b.inject(Fault::KernelFails {
        device: 1,
        entry: "add".into(),
        late: false,
    });
    let exec = Executor::new(b);
    let msg = session(&exec, &c)
        .err()
        .expect("setup must fail")
        .to_string();
    assert!(msg.contains("add0[") && msg.contains("cpu1"), "{msg}");
}

#[test]
fn a_lost_device_is_reported() {
    let c = faulty_case();
    let b = backend(&c);
    b.inject(Fault::DeviceLost {
        device: 0,
        after: 3,
    });
    let exec = Executor::new(b);
    let msg = match session(&exec, &c) {
        Err(e) => e.to_string(),
        Ok(mut s) => s.render(&()).err().expect("the device is gone").to_string(),
    };
    assert!(msg.contains("lost"), "{msg}");
}

#[test]
fn out_of_memory_names_the_resource() {
    let c = Case {
        contexts: vec![0],
        per_device: 1,
        adds: vec![],
        gather_on: None,
        scales: vec![],
    };
    let exec = Executor::new(SimBackend::new(vec![SimDevice::gpu("small").memory(32)]));
    let msg = session(&exec, &c)
        .err()
        .expect("64 bytes do not fit in 32")
        .to_string();
    assert!(
        msg.contains("split[0].out") && msg.contains("out of memory"),
        "{msg}"
    );
}
