//! Frames in flight: `Renderer::render_views` keeps two frames going (the second on copies of
//! what frames write) and must hand back, in order, the images that rendering the views one by
//! one gives, bit for bit; with filters that work in place and on scratch buffers; and when a
//! device is lost in the middle of a sweep.

use crate::common::*;

use std::sync::Arc;

use drr::engine::backend::sim::{Fault, SimBackend, SimDevice};
use drr::engine::{Executor, Placement};
use drr::vocab::View;
use drr::{ConeBeam, Renderer, Setup};

/// Largest |pixel| (HU phantoms integrate to negative values without a HU->mu filter).
fn peak(image: &drr::Image) -> f32 {
    image.data.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn sweep(n: usize, dim: [usize; 2]) -> Vec<View> {
    (0..n)
        .map(|k| {
            View::new(
                ConeBeam {
                    dim,
                    gantry_angle_deg: 360.0 * k as f64 / n as f64,
                    ..ConeBeam::default()
                }
                .projection(),
            )
        })
        .collect()
}

#[test]
fn a_profile_of_overlapping_frames_counts_their_wall_time_once() {
    let exec = sim(1);
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let graph =
        Arc::new(drr::parse_graph("p", &march_graph("Trilinear", 1.0, 1, "Buffer")).unwrap());
    let mut r = Renderer::new(&exec, graph, vol, [24, 24]).unwrap();
    let mut frames = Vec::new();
    r.render_views(&sweep(6, [24, 24]), |_, _, f| {
        frames.push(f);
        Ok(())
    })
    .unwrap();
    let records: Vec<drr::engine::trace::FrameRecords> = frames.iter().map(Into::into).collect();
    let p = drr::engine::profile(r.plan(), &records);
    // Each frame is submitted before the one before it is taken, so their [start, start +
    // wall) spans overlap: their union, the profile's wall time, is less than their sum.
    assert!(frames[1..].iter().all(|f| f.overlapped));
    let sum: u64 = frames.iter().map(|f| f.wall_ns).sum();
    assert!(p.wall_ns < sum, "{} >= {sum}", p.wall_ns);
    let first = frames.iter().map(|f| f.started_ns).min().unwrap();
    let last = frames
        .iter()
        .map(|f| f.started_ns + f.wall_ns)
        .max()
        .unwrap();
    assert_eq!(p.wall_ns, last - first, "the spans chain without a gap");
}

/// Renders `views` through render_views: (images, frames' overlapped flags).
fn pipelined<B: drr::engine::Backend>(
    r: &mut Renderer<B>,
    views: &[View],
) -> (Vec<drr::Image>, Vec<bool>) {
    let (mut images, mut overlapped) = (Vec::new(), Vec::new());
    r.render_views(views, |i, image, frame| {
        assert_eq!(i, images.len(), "frames come back in order");
        images.push(image);
        overlapped.push(frame.overlapped);
        Ok(())
    })
    .unwrap();
    (images, overlapped)
}

fn one_by_one<B: drr::engine::Backend>(r: &mut Renderer<B>, views: &[View]) -> Vec<drr::Image> {
    views
        .iter()
        .map(|v| {
            let (image, frame) = r.render_view_frame(v).unwrap();
            assert!(!frame.overlapped, "a lone frame has nothing to run beside");
            image
        })
        .collect()
}

const FILTERED: &str = r#"(version: 1, nodes: {
    "split": Decompose(bricks_per_device: 2),
    "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194)]),
    "march": RayMarch(model: Trilinear, step_voxels: 0.6),
    "post": PostFilter(ops: [GainOffset(gain: 1.5, offset: 0.25), Gaussian2D(sigma_px: 1.2)]),
    "sum": Composite(on: Host),
    "film": GlobalFilter(ops: [Gaussian2D(sigma_px: 0.8), Normalise, Gamma(gamma: 0.7)]),
}, edges: [("split", "mu"), ("mu", "march"), ("march", "post"), ("post", "sum"), ("sum", "film")])"#;

#[test]
fn frames_in_flight_give_the_images_of_frames_one_by_one() {
    let exec = sim(2);
    let vol = Arc::new(drr::phantom::thorax([40, 36, 30]));
    let views = sweep(7, [36, 40]);
    for text in [
        march_graph("Trilinear", 0.7, 1, "Buffer"),
        march_graph("Exact", 1.0, 2, "Buffer"),
        FILTERED.to_string(),
    ] {
        let graph = Arc::new(drr::parse_graph("pipelined", &text).unwrap());
        let mut r = Renderer::new(&exec, graph.clone(), vol.clone(), [36, 40]).unwrap();
        let (images, overlapped) = pipelined(&mut r, &views);
        assert_eq!(r.session().overlap(), None, "{text}");
        // Every frame but the first ran beside the one before it.
        assert!(!overlapped[0]);
        assert!(overlapped[1..].iter().all(|&o| o), "{text}: {overlapped:?}");
        let mut lone = Renderer::new(&exec, graph, vol.clone(), [36, 40]).unwrap();
        let expected = one_by_one(&mut lone, &views);
        for (k, (a, b)) in images.iter().zip(&expected).enumerate() {
            assert!(peak(b) > 0.0);
            assert_eq!(a.data, b.data, "{text}: view {k}");
        }
        // Frames one by one after a pipelined sweep, and a sweep again: still the same.
        assert_eq!(one_by_one(&mut r, &views[..2]), expected[..2].to_vec());
        assert_eq!(pipelined(&mut r, &views).0, expected);
    }
}

#[test]
fn smaller_detectors_than_the_largest_overlap_too() {
    let exec = sim(1);
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let graph =
        Arc::new(drr::parse_graph("p", &march_graph("Trilinear", 1.0, 1, "Buffer")).unwrap());
    let mut views = sweep(4, [20, 24]);
    views.extend(sweep(3, [32, 30]));
    let mut r = Renderer::new(&exec, graph.clone(), vol.clone(), [32, 30]).unwrap();
    let (images, _) = pipelined(&mut r, &views);
    let mut lone = Renderer::new(&exec, graph, vol, [32, 30]).unwrap();
    let expected = one_by_one(&mut lone, &views);
    for (a, b) in images.iter().zip(&expected) {
        assert_eq!((a.rows, a.cols), (b.rows, b.cols));
        assert_eq!(a.data, b.data);
    }
}

fn two_devices() -> Executor<SimBackend> {
    drr::open_simulated(vec![
        SimDevice::cpu("sim0").context(0),
        SimDevice::cpu("sim1").context(0),
    ])
}

#[test]
fn a_device_lost_mid_sweep_leaves_no_view_out() {
    let exec = two_devices();
    let vol = Arc::new(drr::phantom::thorax([40, 36, 30]));
    let graph =
        Arc::new(drr::parse_graph("lost", &march_graph("Trilinear", 0.7, 1, "Buffer")).unwrap());
    let views = sweep(6, [36, 40]);
    let setup = Setup {
        max_detector: [36, 40],
        weights: Some(vec![1.0, 1.0]),
        ..Setup::default()
    };
    let mut r = Renderer::with(&exec, graph.clone(), vol.clone(), setup).unwrap();
    r.render_view_frame(&views[0]).unwrap();
    // sim1 takes a few more commands (two frames' marches and downloads at most), then is gone.
    exec.backend().inject(Fault::DeviceLost {
        device: 1,
        after: 3,
    });
    let mut frames = Vec::new();
    let mut images = Vec::new();
    r.render_views(&views, |_, image, frame| {
        images.push(image);
        frames.push(frame);
        Ok(())
    })
    .unwrap();
    assert_eq!(images.len(), views.len());
    let on_sim1 = |f: &drr::engine::Frame<drr::vocab::Drr>| {
        f.records
            .iter()
            .any(|c| c.queue.placement() == Placement::Device(drr::engine::DeviceId(1)))
    };
    // From the loss on, sim0 renders alone: its own images, bit for bit.
    let lost = frames
        .iter()
        .position(|f| !on_sim1(f))
        .expect("sim1 was lost");
    // It was lost with frames in flight: the first frame rendered on both devices.
    assert_eq!(lost, 1, "{:?}", r.warnings());
    assert!(
        r.warnings()
            .iter()
            .any(|w| matches!(w, drr::Warning::DeviceLost { device, .. } if device == "cpu1")),
        "{:?}",
        r.warnings()
    );
    assert!(frames[lost..].iter().all(|f| !on_sim1(f)));
    let alone = exec.devices()[..1].to_vec();
    let mut survivor = Renderer::with(
        &exec,
        graph,
        vol,
        Setup {
            max_detector: [36, 40],
            devices: Some(&alone),
            ..Setup::default()
        },
    )
    .unwrap();
    let expected = one_by_one(&mut survivor, &views);
    for k in lost..views.len() {
        assert_eq!(images[k].data, expected[k].data, "view {k}");
    }
    for k in 0..lost {
        assert!(max_abs_diff(&images[k], &expected[k]) <= 8.0 * f32::EPSILON * peak(&expected[k]));
    }
}

#[test]
fn an_error_in_the_callback_stops_the_sweep_and_leaves_nothing_queued() {
    let exec = sim(1);
    let vol = Arc::new(drr::phantom::thorax([24, 24, 20]));
    let graph = Arc::new(drr::parse_graph("p", &march_graph("Nearest", 1.0, 1, "Buffer")).unwrap());
    let views = sweep(5, [16, 16]);
    let mut r = Renderer::new(&exec, graph, vol, [16, 16]).unwrap();
    let mut seen = 0;
    let e = r
        .render_views(&views, |i, _, _| {
            seen += 1;
            if i == 2 {
                Err(drr::DrrError::other("enough"))
            } else {
                Ok(())
            }
        })
        .unwrap_err();
    assert!(e.to_string().contains("enough"), "{e}");
    assert_eq!(seen, 3);
    assert_eq!(r.session().in_flight(), 0);
    // A bad view is refused before anything renders.
    let mut bad = views.clone();
    bad[3].projection.rows = 0;
    seen = 0;
    assert!(
        r.render_views(&bad, |_, _, _| {
            seen += 1;
            Ok(())
        })
        .is_err()
    );
    assert_eq!(seen, 0);
}

#[test]
fn streamed_bricks_render_one_frame_at_a_time_and_say_why() {
    // 60 kB per device really (they report more), a 173 kB volume: only streaming fits.
    let exec = drr::open_simulated(
        (0..2)
            .map(|i| {
                SimDevice::cpu(&format!("sim{i}"))
                    .memory(1 << 30)
                    .context(0)
            })
            .collect(),
    );
    for device in 0..2 {
        exec.backend().inject(Fault::OutOfMemory {
            device,
            limit_bytes: 60_000,
        });
    }
    let vol = volume([40, 36, 30], [1.0; 3], [-20.0, -18.0, -15.0], |x, y, z| {
        0.01 + 0.001 * ((x * 3 + y * 5 + z * 7) % 13) as f32
    });
    let text = r#"(version: 1, nodes: {
        "split": Decompose(policy: Auto),
        "march": RayMarch(model: Trilinear, step_voxels: 0.7),
        "sum": Composite(),
    }, edges: [("split", "march"), ("march", "sum")])"#;
    let graph = Arc::new(drr::parse_graph("streamed", text).unwrap());
    let setup = || Setup {
        max_detector: [16, 18],
        weights: Some(vec![1.0, 1.0]),
        ..Setup::default()
    };
    let mut r = Renderer::with(&exec, graph.clone(), vol.clone(), setup()).unwrap();
    assert_eq!(r.plan().stream_slots, Some(2), "{}", r.plan());
    let views = sweep(3, [16, 18]);
    let (images, overlapped) = pipelined(&mut r, &views);
    assert!(overlapped.iter().all(|&o| !o));
    let why = r.session().overlap().expect("a reason");
    assert!(why.contains("streamed"), "{why}");
    drop(r); // the devices hold one renderer's slots
    let mut lone = Renderer::with(&exec, graph, vol, setup()).unwrap();
    assert_eq!(images, one_by_one(&mut lone, &views));
}

#[test]
fn render_views_into_fills_a_stack_with_the_images_render_views_gives() {
    let exec = sim(2);
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let graph = Arc::new(drr::parse_graph("f", FILTERED).unwrap());
    let mut r = Renderer::new(&exec, graph, vol, [20, 24]).unwrap();
    let views = sweep(5, [20, 24]);
    let (images, _) = pipelined(&mut r, &views);
    let mut stack = vec![f32::NAN; 5 * 20 * 24];
    let mut order = Vec::new();
    r.render_views_into(&views, &mut stack, |i, frame| {
        assert!(
            frame.output.is_empty(),
            "the output went back to the session"
        );
        order.push(i);
        Ok(())
    })
    .unwrap();
    assert_eq!(order, [0, 1, 2, 3, 4]);
    for (k, image) in images.iter().enumerate() {
        assert!(peak(image) > 0.0);
        assert_eq!(&stack[k * 480..(k + 1) * 480], &image.data[..], "view {k}");
    }
    let err = r
        .render_views_into(&views, &mut stack[..480], |_, _| Ok(()))
        .unwrap_err();
    assert!(err.to_string().contains("need 2400 floats"), "{err}");
}
