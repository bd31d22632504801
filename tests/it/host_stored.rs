//! Bricks stored on the host where only CPUs render (nodes/vocab/stored.rs): the one-pass
//! conversion gives the images the device's two-step path gives (convert in place, quantise
//! into a second buffer, occupancy and minima on the device), bit for bit, for every storage,
//! with and without pre-filters, in one brick and in several.
//!
//! The two-step path runs where a GPU renders (a simulated one: the same CPU mirrors of the
//! kernels), or on OpenCL through a session planned on the graph as written; the renderer takes
//! the one-pass path on CPUs. Equal images from the same march mean equal bricks and grids
//! (the march reads every voxel a ray crosses, and skips only blocks the occupancy says are 0).

use crate::common::*;

use std::sync::Arc;

use drr::ConeBeam;
use drr::engine::backend::sim::SimDevice;
use drr::engine::{Backend, Executor, Plan, Session};
use drr::vocab::{Subject, View, ViewBatch};
use drr::{Image, Renderer};

fn graph(ops: &str, model: &str, storage: &str, bricks: usize) -> String {
    format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(bricks_per_device: {bricks}),
            "mu": PreFilter(ops: [{ops}]),
            "march": RayMarch(model: {model}, step_voxels: 0.7, sampler: Buffer, storage: {storage},
                              accumulator: Kahan),
            "sum": Composite(),
        }}, edges: [("split", "mu"), ("mu", "march"), ("march", "sum")])"#
    )
}

/// HU with air, soft tissue and bone, and a block of air inside (skipped blocks).
fn ct() -> Arc<drr::Volume> {
    volume(
        [34, 27, 23],
        [1.1, 0.9, 1.4],
        [-17.0, -12.0, -16.0],
        |x, y, z| {
            if (10..19).contains(&x) && (8..17).contains(&y) && (6..15).contains(&z) {
                -1000.0
            } else if (x * 3 + y * 5 + z * 7) % 13 == 0 {
                1200.0
            } else {
                -300.0 + ((x * 7 + y * 11 + z * 13) % 29) as f32 * 37.0
            }
        },
    )
}

fn projection() -> drr::geometry::Projection {
    ConeBeam {
        sad_mm: 260.0,
        sid_mm: 460.0,
        dim: [28, 33],
        detector_size_mm: [95.0, 105.0],
        gantry_angle_deg: 35.0,
        ..ConeBeam::default()
    }
    .projection()
}

const CHAINS: [&str; 3] = [
    "",
    "HuToMu(mu_water_per_mm: 0.0194)",
    "HuToMu(mu_water_per_mm: 0.0194), GainOffset(gain: 1.3, offset: -0.004), \
     Threshold(below: 0.001), Clamp(low: 0.0, high: 0.05)",
];

/// The image of a session planned on `graph` as written (no rewrite), on `exec`'s devices.
fn two_step<B: Backend>(exec: &Executor<B>, graph: &str, v: &Arc<drr::Volume>) -> Vec<f32> {
    let graph = Arc::new(drr::parse_graph("test", graph).unwrap());
    let p = projection();
    let subject = Arc::new(Subject {
        volume: v.clone(),
        detector: [p.rows, p.cols],
        batch: 1,
    });
    let devices = exec.devices().to_vec();
    let weights = vec![1.0; devices.len()];
    let plan = Plan::build(&graph, &devices, &weights, &*subject).unwrap();
    let mut s = Session::new(exec, graph, plan, subject).unwrap();
    let frame = s.render(&ViewBatch::from(View::new(p))).unwrap();
    bytemuck::cast_slice(&frame.output.bytes()[..p.rows * p.cols * 4]).to_vec()
}

/// The renderer's image, and whether its plan kept a pre-filter (the two-step path does).
fn rendered<B: Backend>(exec: &Executor<B>, graph: &str, v: &Arc<drr::Volume>) -> (Image, bool) {
    let graph = Arc::new(drr::parse_graph("test", graph).unwrap());
    let p = projection();
    let mut r = Renderer::new(exec, graph, v.clone(), [p.rows, p.cols]).unwrap();
    let kept = r
        .plan()
        .instances
        .iter()
        .any(|i| i.node_kind == "PreFilter");
    (r.render(&p).unwrap(), kept)
}

#[test]
fn one_pass_host_bricks_render_what_the_two_step_path_renders_cpu_reference() {
    let gpu = drr::open_simulated(vec![SimDevice::gpu("gpu").context(0)]);
    let cpu = sim(1);
    let v = ct();
    let mu = Arc::new(drr::Volume {
        data: v
            .data
            .iter()
            .map(|h| 0f32.max(0.0194 * (1.0 + h / 1000.0)))
            .collect::<Vec<f32>>()
            .into(),
        units: drr::Units::MuPerMm,
        ..(*v).clone()
    });
    for (k, ops) in CHAINS.iter().enumerate() {
        // Without pre-filters the volume is attenuation already.
        let vol = if k == 0 { &mu } else { &v };
        let filters = k > 0;
        for model in ["Exact", "Trilinear"] {
            for storage in ["F32", "I16", "F16"] {
                for bricks in [1, 2] {
                    let g = graph(ops, model, storage, bricks);
                    let ((a, two), (b, one)) = (rendered(&gpu, &g, vol), rendered(&cpu, &g, vol));
                    let what = format!("{model} {storage} {bricks} bricks, ops [{ops}]");
                    assert_eq!((two, one), (filters, false), "{what}: which path");
                    assert!(b.max() > 0.1, "{what}: {}", b.max());
                    assert!(a.data == b.data, "{what}: {}", max_abs_diff(&a, &b));
                }
            }
        }
    }
}

#[test]
fn one_pass_host_bricks_render_what_the_two_step_path_renders_opencl() {
    let Some(cl) = opencl_one() else { return };
    let v = ct();
    for ops in &CHAINS[1..] {
        for model in ["Exact", "Trilinear"] {
            for storage in ["F32", "I16"] {
                let g = graph(ops, model, storage, 2);
                let ((b, kept), a) = (rendered(&cl, &g, &v), two_step(&cl, &g, &v));
                let what = format!("{model} {storage}, ops [{ops}]");
                assert!(!kept, "{what}: the renderer kept the pre-filter");
                assert!(b.max() > 0.1, "{what}: {}", b.max());
                assert!(a == b.data, "{what}: images differ");
            }
        }
    }
}
