//! Decomposition invariance: 2, 3 and 7 bricks give the image of 1 brick.
//!
//! Every brick samples the same global lattice along each ray and owns a disjoint interval of
//! it (the planes between bricks are computed with the same float expression on both sides),
//! and bricks store a one-voxel halo, so every sample reads the same voxels as in the unsplit
//! volume. The only difference is how the float sums are grouped: each brick's Kahan sum is
//! within 2 ulp of exact and the compositor adds n partial sums, so pixels agree within
//! (n + 2) ulp of the largest pixel. We allow 4 n ulp.

use crate::common::*;

/// 29 x 23 x 19 = 12673 voxels.
fn random_volume() -> std::sync::Arc<drr::Volume> {
    speckled([29, 23, 19], [1.1, 0.9, 1.7], [-15.0, -9.0, -16.0])
}

fn views() -> Vec<drr::Projection> {
    cone_views(&[0.0, 37.0, 90.0, 211.0], [40, 48], [120.0, 144.0])
}

fn check<B: drr::engine::Backend>(exec: &drr::engine::Executor<B>, sampler: &str) {
    let vol = random_volume();
    for model in ["Trilinear", "Nearest"] {
        for axis in ["X", "Y", "Z"] {
            let graph = |n: usize| {
                march_graph(model, 0.5, n, sampler)
                    .replace("Decompose(", &format!("Decompose(axis: {axis}, "))
            };
            for p in views() {
                let one = render(exec, &graph(1), &vol, &p);
                assert!(one.max() > 0.1, "the view must see the volume");
                for n in [2, 3, 7] {
                    let many = render(exec, &graph(n), &vol, &p);
                    let tol = 4.0 * n as f32 * f32::EPSILON * one.max();
                    let d = max_abs_diff(&one, &many);
                    assert!(
                        d <= tol,
                        "{model} {sampler} axis {axis}, {n} bricks: max difference {d} > {tol}"
                    );
                }
            }
        }
    }
}

#[test]
fn bricks_add_up_to_the_whole_cpu_reference() {
    check(&sim(1), "Buffer");
}

#[test]
fn bricks_add_up_to_the_whole_opencl() {
    if let Some(exec) = opencl_one() {
        check(&exec, "Buffer");
    }
}

#[test]
fn bricks_add_up_to_the_whole_opencl_images() {
    if let Some(exec) = opencl_one() {
        check(&exec, "Image");
    }
}

#[test]
fn a_share_larger_than_max_brick_voxels_is_split_into_bricks_under_it() {
    use std::sync::Arc;
    let exec = sim(2);
    let vol = random_volume(); // 29 x 23 x 19 = 12673 voxels
    let devices = exec.devices().to_vec();
    let text = |cap: u64| {
        march_graph("Trilinear", 0.5, 1, "Buffer").replace(
            "Decompose(",
            &format!("Decompose(max_brick_voxels: {cap}, "),
        )
    };
    let p = &views()[1];
    let one = render(
        &sim(1),
        &march_graph("Trilinear", 0.5, 1, "Buffer"),
        &vol,
        p,
    );
    // One device: 12673 / 4000 -> 4 bricks. Two equal devices: 6337 each -> 2 bricks each.
    for (on, cap, bricks) in [(1, 4000, 4), (2, 4000, 4), (1, 20000, 1), (2, 7000, 2)] {
        let graph = Arc::new(drr::parse_graph("cap", &text(cap)).unwrap());
        let setup = drr::Setup {
            max_detector: [p.rows, p.cols],
            devices: Some(&devices[..on]),
            weights: Some(vec![1.0; on]),
            ..drr::Setup::default()
        };
        let mut r = drr::Renderer::with(&exec, graph, vol.clone(), setup).unwrap();
        let parts = &r.plan().parts;
        assert_eq!(parts.len(), bricks, "{on} device(s), cap {cap}");
        for part in parts {
            let b = &part.info.brick;
            assert!(b.core_voxels() as u64 <= cap, "{} > {cap}", b.core_voxels());
        }
        let many = r.render(p).unwrap();
        let tol = 4.0 * bricks as f32 * f32::EPSILON * one.max();
        assert!(max_abs_diff(&one, &many) <= tol);
    }
    let bad = drr::parse_graph("cap", &text(0)).unwrap_err().to_string();
    assert!(bad.contains("max_brick_voxels"), "{bad}");
}

#[test]
fn tiles_are_added_where_most_of_them_are_and_give_the_hosts_sum() {
    use std::sync::Arc;
    let exec = sim(2);
    let vol = random_volume(); // 12673 voxels
    let devices = exec.devices().to_vec();
    let p = &views()[1];
    let text = |on: &str| {
        march_graph("Trilinear", 0.5, 1, "Buffer")
            .replace("Decompose(", "Decompose(max_brick_voxels: 4000, ")
            .replace("Composite()", &format!("Composite(on: {on})"))
    };
    // (weights, where Auto adds the tiles): 3:1 gives sim0 three bricks and sim1 one, so the
    // tiles are added on sim0 and sim1's is staged there; 1:1, two each: on the host.
    for (weights, auto) in [
        (
            vec![3.0, 1.0],
            drr::engine::Placement::Device(devices[0].id),
        ),
        (vec![1.0, 1.0], drr::engine::Placement::Host),
    ] {
        let renderer = |on: &str| {
            let setup = drr::Setup {
                max_detector: [p.rows, p.cols],
                devices: Some(&devices),
                weights: Some(weights.clone()),
                ..drr::Setup::default()
            };
            let graph = Arc::new(drr::parse_graph("on", &text(on)).unwrap());
            drr::Renderer::with(&exec, graph, vol.clone(), setup).unwrap()
        };
        let (mut auto_r, mut host_r) = (renderer("Auto"), renderer("Host"));
        let sum = |r: &drr::Renderer<_>| {
            r.plan()
                .instances
                .iter()
                .find(|i| i.label == "sum")
                .map(|i| i.placement)
        };
        assert_eq!(sum(&auto_r), Some(auto), "{}", auto_r.plan());
        assert_eq!(sum(&host_r), Some(drr::engine::Placement::Host));
        let (a, h) = (auto_r.render(p).unwrap(), host_r.render(p).unwrap());
        assert!(h.max() > 0.1);
        // The same tiles added in the same order, wherever: bit for bit.
        assert_eq!(a.data, h.data, "weights {weights:?}");
    }
}

#[test]
fn a_devices_bricks_march_side_by_side_on_its_compute_queues() {
    use drr::engine::backend::sim::SimDevice;
    use drr::engine::{Lane, Queue};
    use std::sync::Arc;
    let vol = random_volume();
    let p = &views()[1];
    let graph =
        Arc::new(drr::parse_graph("q", &march_graph("Trilinear", 0.5, 2, "Buffer")).unwrap());
    // (image, (queue, start, end) of each brick's march kernel)
    let run = |queues: u8| {
        let exec = drr::open_simulated(vec![SimDevice::gpu("sim0").queues(queues)]);
        let mut r =
            drr::Renderer::new(&exec, graph.clone(), vol.clone(), [p.rows, p.cols]).unwrap();
        // The second frame: setup left the queues' virtual clocks apart.
        r.render_frame(p).unwrap();
        let (image, frame) = r.render_frame(p).unwrap();
        let marches: Vec<(Queue, u64, u64)> = frame
            .records
            .iter()
            .filter(|c| c.label.starts_with("march[") && c.what.starts_with("march"))
            .map(|c| {
                let t = c.device.expect("a device command");
                (c.queue, t.start_ns, t.end_ns)
            })
            .collect();
        assert_eq!(marches.len(), 2, "{}", r.plan());
        (image, marches)
    };
    let (one, m1) = run(1);
    let (two, m2) = run(2);
    assert!(one.max() > 0.1);
    // The same tiles added in the same order: bit for bit.
    assert_eq!(one.data, two.data);
    let d = drr::engine::DeviceId(0);
    assert!(m1.iter().all(|m| m.0 == Queue::Device(d, Lane::Compute(0))));
    assert!(m1[1].1 >= m1[0].2, "one queue runs them in turn: {m1:?}");
    assert_eq!(
        [m2[0].0, m2[1].0],
        [
            Queue::Device(d, Lane::Compute(0)),
            Queue::Device(d, Lane::Compute(1))
        ]
    );
    assert!(
        m2[0].1 < m2[1].2 && m2[1].1 < m2[0].2,
        "two queues overlap them: {m2:?}"
    );
}
