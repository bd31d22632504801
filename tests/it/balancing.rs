//! Ranked devices, load- and memory-balanced bricks, streaming, culling and dynamic
//! rebalancing, on simulated devices of unequal speed and memory (virtual clock: a march costs
//! its samples), each compared with the image of one device holding one brick. Tolerances as
//! in tests/it/decomposition.rs: summation order only, 4 n ulp of the image maximum.

use crate::common::dense::{
    DETECTOR, VOLUME_BYTES, graph, reference, reference_of, same, setup, sim_devices, view,
    view_on, vol,
};
use crate::common::*;

use std::sync::Arc;

use drr::engine::backend::sim::SimBackend;
use drr::{ConeBeam, Renderer, Setup};

fn shares(r: &Renderer<SimBackend>) -> Vec<f64> {
    let plan = r.plan();
    let mut v = vec![0.0; plan.devices.len()];
    for p in &plan.parts {
        let b = &p.info.brick;
        v[p.device.0] += b.core_voxels() as f64;
    }
    let t: f64 = v.iter().sum();
    v.iter().map(|x| x / t).collect()
}

#[test]
fn load_balanced_bricks_follow_measured_ranks() {
    let exec = sim_devices(&[(1.0, 1 << 30), (3.0, 1 << 30)]);
    let mut r = Renderer::with(
        &exec,
        graph("policy: LoadBalanced", "Trilinear"),
        vol(),
        setup(),
    )
    .unwrap();
    // Calibration measured the simulated speeds: 1 : 3.
    let w = r.weights();
    assert!((w[1] / w[0] - 3.0).abs() < 0.3, "weights {w:?}");
    let s = shares(&r);
    assert!((s[1] - 0.75).abs() < 0.04, "voxel shares {s:?}");
    same(&r.render(&view()).unwrap(), &reference(), 2);
}

#[test]
fn auto_falls_back_to_memory_balance_then_streams() {
    let bytes = VOLUME_BYTES;
    // Load-balanced by speed would put 3/4 on the small device, which cannot hold it.
    let exec = sim_devices(&[(3.0, bytes / 2), (1.0, 4 * bytes)]);
    let mut r = Renderer::with(&exec, graph("policy: Auto", "Trilinear"), vol(), setup()).unwrap();
    assert!(
        r.plan().parts[0].summary.contains("memory-balanced"),
        "{}",
        r.plan().parts[0].summary
    );
    assert!(r.plan().stream_slots.is_none());
    let s = shares(&r);
    assert!(
        s[0] < 0.3,
        "the small device must get the smaller share: {s:?}"
    );
    same(&r.render(&view()).unwrap(), &reference(), 2);

    // Both together smaller than the volume: streamed through two slots per device.
    // (A small detector: every streamed brick keeps a tile of it.)
    let budget = 100_000; // 80 kB usable each: 160 kB together, less than the 173 kB volume
    let exec = sim_devices(&[(1.0, budget), (1.0, budget)]);
    let small = view_on([16, 18]);
    let expected = reference_of(&small);
    let mut r = Renderer::with(
        &exec,
        graph("policy: Auto", "Trilinear"),
        vol(),
        Setup {
            max_detector: [16, 18],
            ..Setup::default()
        },
    )
    .unwrap();
    assert_eq!(r.plan().stream_slots, Some(2), "{}", r.plan());
    let n = r.plan().parts.len();
    assert!(n > 2, "streaming needs more bricks than devices");
    for f in 0..2 {
        let img = r.render(&small).unwrap();
        same(&img, &expected, n);
        // The device never held more than its budget (bricks plus the tile it renders into).
        for d in 0..2 {
            assert!(
                exec.backend().allocated_bytes(d) <= budget,
                "frame {f}: device {d} holds {} B",
                exec.backend().allocated_bytes(d)
            );
        }
    }
}

#[test]
fn fixed_policies_that_do_not_fit_say_so() {
    let exec = sim_devices(&[(1.0, 100_000), (1.0, 100_000)]);
    let e = Renderer::with(
        &exec,
        graph("policy: LoadBalanced", "Trilinear"),
        vol(),
        setup(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("do not fit") && e.contains("Auto"), "{e}");
}

#[test]
fn empty_bricks_and_bricks_out_of_view_are_not_rendered() {
    // Air in the upper half of z: its bricks have no occupied block.
    // (Below z = 12, so the third brick's halo, z 15..25, is air too.)
    let v = volume([32, 32, 32], [1.0; 3], [-16.0; 3], |x, y, z| {
        if z < 12 {
            0.01 + 0.001 * ((x + y) % 5) as f32
        } else {
            0.0
        }
    });
    let exec = sim(1);
    let p = ConeBeam {
        sad_mm: 300.0,
        sid_mm: 500.0,
        dim: [40, 40],
        detector_size_mm: [120.0, 120.0],
        gantry_angle_deg: 20.0,
        ..ConeBeam::default()
    }
    .projection();
    let mut r = Renderer::with(
        &exec,
        graph("policy: Equal, bricks_per_device: 4, axis: Z", "Trilinear"),
        v.clone(),
        Setup {
            max_detector: [40, 40],
            ..Setup::default()
        },
    )
    .unwrap();
    let (img, frame) = r.render_frame(&p).unwrap();
    let marched: Vec<&str> = frame
        .records
        .iter()
        .filter(|c| drr::calibration::is_march(&c.what))
        .map(|c| c.label.as_str())
        .collect();
    assert_eq!(
        marched,
        vec!["march[0]", "march[1]"],
        "only the two bricks with contents are rendered"
    );
    same(
        &img,
        &render(&exec, &march_graph("Trilinear", 0.7, 1, "Buffer"), &v, &p),
        4,
    );

    // A narrow detector that sees only part of the volume: bricks it misses are skipped.
    let narrow = ConeBeam {
        sad_mm: 300.0,
        sid_mm: 500.0,
        dim: [8, 40],
        detector_size_mm: [10.0, 120.0],
        image_center_px: Some([-20.0, 19.5]),
        gantry_angle_deg: 20.0,
        ..ConeBeam::default()
    }
    .projection();
    let (img, frame) = r.render_frame(&narrow).unwrap();
    let marched = frame
        .records
        .iter()
        .filter(|c| drr::calibration::is_march(&c.what))
        .count();
    assert_eq!(marched, 1, "the view sees one brick");
    same(
        &img,
        &render(
            &exec,
            &march_graph("Trilinear", 0.7, 1, "Buffer"),
            &v,
            &narrow,
        ),
        4,
    );
}

#[test]
fn dynamic_rebalancing_converges_to_equal_finish_times() {
    let exec = sim_devices(&[(1.0, 1 << 30), (3.0, 1 << 30)]);
    // Start from equal weights, so the fast device idles.
    let setup = Setup {
        max_detector: DETECTOR,
        weights: Some(vec![1.0, 1.0]),
        ..Setup::default()
    };
    let mut r = Renderer::with(
        &exec,
        graph(
            "policy: Dynamic, rebalance_threshold: 0.1, rebalance_frames: 2",
            "Trilinear",
        ),
        vol(),
        setup,
    )
    .unwrap();
    let reference = reference();
    let mut imbalance = Vec::new();
    for _ in 0..12 {
        let (img, frame) = r.render_frame(&view()).unwrap();
        same(&img, &reference, 2);
        let t = drr::calibration::march_time_by_device(&frame);
        let (a, b) = (t[0].1 as f64, t[1].1 as f64);
        imbalance.push((a - b).abs() / a.max(b));
    }
    assert!(r.rebalances() >= 1, "no rebalance happened: {imbalance:?}");
    assert!(
        imbalance[0] > 0.3,
        "equal bricks on a 1:3 pair must start uneven: {imbalance:?}"
    );
    assert!(
        *imbalance.last().unwrap() <= 0.1,
        "did not converge: {imbalance:?}"
    );
    let w = r.weights();
    assert!((w[1] / w[0] - 3.0).abs() < 0.6, "weights {w:?}");
}

#[test]
fn placement_chooses_the_devices() {
    let exec = sim_devices(&[(1.0, 1 << 30), (1.0, 1 << 30), (1.0, 1 << 30)]);
    let text = r#"(version: 1, placement: (devices: [Index(2), Index(0)]), nodes: {
        "split": Decompose(policy: Equal), "march": RayMarch(), "sum": Composite(),
    }, edges: [("split", "march"), ("march", "sum")])"#;
    let g = Arc::new(drr::parse_graph("placed", text).unwrap());
    let r = Renderer::with(&exec, g, vol(), setup()).unwrap();
    let used: Vec<usize> = r.plan().parts.iter().map(|p| p.device.0).collect();
    assert_eq!(used, vec![0, 2]);
    let bad = r#"(version: 1, placement: (devices: [Kind(Gpu)]), nodes: { "split": Decompose(), "march": RayMarch(), "sum": Composite() }, edges: [("split", "march"), ("march", "sum")])"#;
    let e = Renderer::with(
        &exec,
        Arc::new(drr::parse_graph("bad", bad).unwrap()),
        vol(),
        Setup::default(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("no device matches Kind(Gpu)"), "{e}");
}
