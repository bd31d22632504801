//! Device mix: two PoCL devices (POCL_DEVICES="pthread pthread") render the image one device
//! renders. PoCL reads POCL_DEVICES once, so each test runs in a process of its own
//! (common::child).

use crate::common::*;

use std::sync::Arc;

use drr::engine::backend::opencl::OpenClBackend;
use drr::engine::{Executor, Placement};
use drr::{ConeBeam, Renderer};

/// Both PoCL devices; in a test that began with `in_child!(TWO_POCL_DEVICES)`.
fn two_devices() -> Option<Executor<OpenClBackend>> {
    let exec = opencl()?;
    assert!(
        exec.devices().len() >= 2,
        "POCL_DEVICES=\"pthread pthread\" should give two devices, got {}",
        exec.devices().len()
    );
    Some(exec)
}

#[test]
fn two_devices_render_what_one_renders() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = two_devices() else { return };
    let vol = Arc::new(drr::phantom::thorax([40, 36, 30]));
    let graph = |per: usize| {
        Arc::new(
            drr::parse_graph(
                "mix",
                &drr::DEFAULT_GRAPH
                    .replace("bricks_per_device: 1", &format!("bricks_per_device: {per}")),
            )
            .unwrap(),
        )
    };
    let view = ConeBeam {
        dim: [48, 56],
        gantry_angle_deg: 60.0,
        ..ConeBeam::default()
    };
    let p = view.projection();
    let devices = exec.devices().to_vec();

    // Two devices, one brick each, against one device with two bricks: the same bricks and
    // the same kernels, composited in the same order, so the images are bit for bit equal.
    // Equal ranks: calibrated ones would move the split with timing noise.
    let setup = drr::Setup {
        max_detector: view.dim,
        devices: Some(&devices[..2]),
        weights: Some(vec![1.0, 1.0]),
        ..drr::Setup::default()
    };
    let mut both = Renderer::with(&exec, graph(1), vol.clone(), setup).unwrap();
    assert_eq!(
        both.plan()
            .parts
            .iter()
            .map(|p| p.device.0)
            .collect::<Vec<_>>(),
        vec![0, 1]
    );
    let mut single =
        Renderer::on_devices(&exec, graph(2), vol.clone(), view.dim, &devices[..1]).unwrap();
    // `Composite(on: Auto)` adds two devices' tiles on the host and one device's tiles on
    // that device: the same sums in the same order either way.
    let sum_at = |r: &Renderer<_>| {
        r.plan()
            .instances
            .iter()
            .find(|i| i.label == "sum")
            .map(|i| i.placement)
    };
    assert_eq!(sum_at(&both), Some(Placement::Host));
    assert_eq!(sum_at(&single), Some(Placement::Device(devices[0].id)));
    let a = both.render(&p).unwrap();
    let b = single.render(&p).unwrap();
    assert!(a.max() > 0.0);
    assert_eq!(
        a.data, b.data,
        "two devices and one device with the same bricks differ"
    );

    // And one device with one brick: equal within decomposition tolerance (see
    // decomposition.rs); the windowed output is compared in display units.
    let mut whole = Renderer::on_devices(&exec, graph(1), vol, view.dim, &devices[..1]).unwrap();
    let c = whole.render(&p).unwrap();
    assert!(
        max_abs_diff(&a, &c) <= 1.0,
        "display values differ by more than one unit"
    );
}

#[test]
fn frames_in_flight_on_two_devices_give_the_images_of_frames_one_by_one() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = two_devices() else { return };
    let vol = Arc::new(drr::phantom::thorax([40, 36, 30]));
    let devices = exec.devices().to_vec();
    let views: Vec<drr::vocab::View> = (0..5)
        .map(|k| {
            drr::vocab::View::new(
                ConeBeam {
                    dim: [40, 48],
                    gantry_angle_deg: 72.0 * k as f64,
                    ..ConeBeam::default()
                }
                .projection(),
            )
        })
        .collect();
    for model in ["Trilinear", "Exact"] {
        let text = drr::DEFAULT_GRAPH.replace("model: Trilinear", &format!("model: {model}"));
        let graph = Arc::new(drr::parse_graph("mix", &text).unwrap());
        let setup = || drr::Setup {
            max_detector: [40, 48],
            devices: Some(&devices[..2]),
            weights: Some(vec![1.0, 1.0]),
            ..drr::Setup::default()
        };
        let mut r = Renderer::with(&exec, graph.clone(), vol.clone(), setup()).unwrap();
        let mut images = Vec::new();
        r.render_views(&views, |_, image, frame| {
            assert_eq!(frame.overlapped, !images.is_empty());
            images.push(image);
            Ok(())
        })
        .unwrap();
        let mut lone = Renderer::with(&exec, graph, vol.clone(), setup()).unwrap();
        for (k, v) in views.iter().enumerate() {
            let (expected, _) = lone.render_view_frame(v).unwrap();
            assert!(expected.max() > 0.0);
            assert_eq!(images[k].data, expected.data, "{model}, view {k}");
        }
    }
}
