//! Batches: `Renderer::render_batch` marches several views in one launch per brick (march.cl's
//! view index) and must give, bit for bit, the images of rendering the views one at a time: the
//! same rays, sums in the same order, and pixels outside a view's own rectangle (inside the
//! batch's union) marching to an exact 0. On the simulated backend (CPU references) and PoCL
//! (the lane kernel on buffers, the scalar kernel on images), with bricks, two devices, bricks
//! some views cull, K = 1, and batches larger than a frame holds.

use crate::common::*;

use std::sync::Arc;

use drr::engine::backend::sim::Fault;
use drr::engine::{Backend, Executor};
use drr::geometry::Projection;
use drr::vocab::View;
use drr::{ConeBeam, Renderer, Setup};

/// `n` poses within a few degrees of each other (a registration population), cone beam.
fn nearby(n: usize, dim: [usize; 2]) -> Vec<View> {
    (0..n)
        .map(|k| {
            let p = ConeBeam {
                dim,
                gantry_angle_deg: 20.0 + 1.5 * k as f64,
                ..ConeBeam::default()
            }
            .projection();
            View::new(p)
        })
        .collect()
}

/// Views from -y (columns along +x) whose detectors slide towards +x by `shift_px` pixels a
/// view, so that a brick on the +x side is culled in some views of a batch and not others.
fn sliding(n: usize, dim: [usize; 2], shift_px: f64) -> Vec<View> {
    (0..n)
        .map(|k| {
            let mut p: Projection = ConeBeam {
                dim,
                detector_size_mm: [dim[0] as f64 * 2.0, dim[1] as f64 * 2.0],
                gantry_angle_deg: 90.0,
                ..ConeBeam::default()
            }
            .projection();
            assert!(p.col_step_in_world[0] > 0.0, "columns along +x");
            for a in 0..3 {
                p.pixel00_in_world[a] += k as f64 * shift_px * p.col_step_in_world[a];
            }
            View::new(p)
        })
        .collect()
}

fn graph(model: &str, bricks: usize, sum_on: &str, sampler: &str) -> Arc<drr::DrrGraph> {
    let text = format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(bricks_per_device: {bricks}),
            "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194)]),
            "march": RayMarch(model: {model}, step_voxels: 0.7, sampler: {sampler}),
            "sum": Composite(on: {sum_on}),
        }}, edges: [("split", "mu"), ("mu", "march"), ("march", "sum")])"#
    );
    Arc::new(drr::parse_graph("batch", &text).unwrap())
}

fn renderer<B: Backend>(
    exec: &Executor<B>,
    graph: &Arc<drr::DrrGraph>,
    vol: &Arc<drr::Volume>,
    dim: [usize; 2],
    batch: usize,
    devices: Option<&[drr::engine::DeviceInfo]>,
) -> Renderer<B> {
    let setup = Setup {
        max_detector: dim,
        max_batch: batch,
        devices,
        weights: devices.map(|d| vec![1.0; d.len()]),
        ..Setup::default()
    };
    Renderer::with(exec, graph.clone(), vol.clone(), setup).unwrap()
}

/// Renders `views` as one batch (a frame) and one at a time, and asserts the images are equal
/// bit for bit; returns which views' images are not all zero.
fn batch_equals_one_by_one<B: Backend>(
    batched: &mut Renderer<B>,
    single: &mut Renderer<B>,
    views: &[View],
    what: &str,
) -> Vec<bool> {
    let (images, frame) = batched.render_batch_frame(views).unwrap();
    assert_eq!(images.len(), views.len());
    let marches = frame
        .records
        .iter()
        .filter(|r| r.what.contains("march"))
        .count();
    assert!(
        marches <= batched.plan().parts.len(),
        "{what}: {marches} march launches for {} bricks: one a brick, not a view",
        batched.plan().parts.len()
    );
    let mut lit = Vec::new();
    for (k, (v, image)) in views.iter().zip(&images).enumerate() {
        let (expected, _) = single.render_view_frame(v).unwrap();
        assert_eq!(
            (image.rows, image.cols),
            (v.projection.rows, v.projection.cols)
        );
        assert!(
            image.data == expected.data,
            "{what}: view {k} of the batch differs from it rendered alone by {}",
            max_abs_diff(image, &expected)
        );
        lit.push(expected.data.iter().any(|x| *x != 0.0));
    }
    lit
}

#[test]
fn a_batch_gives_the_images_of_its_views_one_at_a_time_on_the_cpu_reference() {
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let views = nearby(5, [20, 24]);
    for model in ["Trilinear", "Nearest", "Exact"] {
        for (devices, bricks, sum_on) in [(1, 1, "Auto"), (1, 3, "Auto"), (2, 1, "Host")] {
            let exec = sim(devices);
            let g = graph(model, bricks, sum_on, "Buffer");
            let mut batched = renderer(&exec, &g, &vol, [20, 24], 8, None);
            let mut single = renderer(&exec, &g, &vol, [20, 24], 1, None);
            assert_eq!(batched.max_batch(), 8);
            let what = format!("{model}, {devices} devices, {bricks} bricks a device");
            let lit = batch_equals_one_by_one(&mut batched, &mut single, &views, &what);
            assert!(lit.iter().all(|l| *l), "{what}: every view sees the thorax");
        }
    }
}

#[test]
fn batches_mixing_culled_and_visible_bricks_equal_the_views_alone() {
    // Air on the -x half, a block of tissue on the +x half: split along x, one brick is empty
    // (culled in every view), and with the detector sliding off the +x side the other is seen
    // by the first views of the batch and missed by the last.
    let vol = volume([32, 12, 10], [2.0; 3], [-31.0, -11.0, -9.0], |x, _, _| {
        if x >= 20 { 0.02 } else { 0.0 }
    });
    let text = r#"(version: 1, nodes: {
        "split": Decompose(bricks_per_device: 2, axis: X),
        "march": RayMarch(model: Trilinear, step_voxels: 0.5, sampler: Buffer),
        "sum": Composite(on: Host),
    }, edges: [("split", "march"), ("march", "sum")])"#;
    let g = Arc::new(drr::parse_graph("culled", text).unwrap());
    let views = sliding(6, [8, 10], 12.0);
    let exec = sim(1);
    let mut batched = renderer(&exec, &g, &vol, [8, 10], 6, None);
    let mut single = renderer(&exec, &g, &vol, [8, 10], 1, None);
    let lit = batch_equals_one_by_one(&mut batched, &mut single, &views, "sliding");
    let last = lit.iter().rposition(|l| *l).expect("a view sees the block");
    assert!(
        lit.iter().any(|l| !l) && last + 1 < views.len(),
        "{lit:?}: the batch should mix views that see the block with views that miss it"
    );
    // A batch of the views past the last that sees it: the brick is culled in all of them, so
    // nothing marches and the images are zero.
    let (images, frame) = batched.render_batch_frame(&views[last + 1..]).unwrap();
    assert!(images.iter().all(|i| i.data.iter().all(|v| *v == 0.0)));
    assert!(!frame.records.iter().any(|r| r.what.contains("march")));
}

#[test]
fn a_batch_of_one_and_batches_past_the_frame_size_render_every_view_in_order() {
    let exec = sim(1);
    let vol = Arc::new(drr::phantom::thorax([24, 22, 20]));
    let g = graph("Trilinear", 2, "Auto", "Buffer");
    let views = nearby(7, [12, 16]);
    let mut batched = renderer(&exec, &g, &vol, [12, 16], 3, None);
    let mut single = renderer(&exec, &g, &vol, [12, 16], 1, None);
    let alone: Vec<drr::Image> = views
        .iter()
        .map(|v| single.render_view_frame(v).unwrap().0)
        .collect();
    // K = 1 through the batch entry point.
    let (one, _) = batched.render_batch_frame(&views[..1]).unwrap();
    assert_eq!(one[0].data, alone[0].data);
    // Seven views in frames of at most three (3, 3, 1), two frames in flight.
    let mut firsts = Vec::new();
    let mut images = Vec::new();
    batched
        .render_batches(&views, |first, batch, _| {
            firsts.push(first);
            images.extend(batch);
            Ok(())
        })
        .unwrap();
    assert_eq!(firsts, vec![0, 3, 6]);
    assert_eq!(images.len(), 7);
    for (k, (a, b)) in images.iter().zip(&alone).enumerate() {
        assert_eq!(a.data, b.data, "view {k}");
    }
    assert_eq!(batched.render_batch(&views).unwrap(), images);
    // A renderer without batches renders them one a frame.
    assert_eq!(single.render_batch(&views).unwrap(), images);
}

#[test]
fn batched_filters_match_and_whole_image_filters_fall_back_to_one_view_a_frame() {
    let exec = sim(1);
    let vol = Arc::new(drr::phantom::thorax([24, 22, 20]));
    let views = nearby(4, [12, 16]);
    let text = |film: &str| {
        format!(
            r#"(version: 1, nodes: {{
                "split": Decompose(bricks_per_device: 2),
                "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194)]),
                "march": RayMarch(model: Trilinear, step_voxels: 0.7, sampler: Buffer),
                "post": PostFilter(ops: [GainOffset(gain: 1.5, offset: 0.25)]),
                "sum": Composite(on: Host),
                "film": GlobalFilter(ops: [{film}]),
            }}, edges: [("split", "mu"), ("mu", "march"), ("march", "post"), ("post", "sum"),
                        ("sum", "film")])"#
        )
    };
    for (film, batches) in [
        ("BeerLambert, Window16(low: 0.1, high: 0.9)", true),
        ("Gaussian2D(sigma_px: 1.0)", false),
        ("Normalise", false),
    ] {
        let g = Arc::new(drr::parse_graph("film", &text(film)).unwrap());
        let mut batched = renderer(&exec, &g, &vol, [12, 16], 4, None);
        let mut single = renderer(&exec, &g, &vol, [12, 16], 1, None);
        assert_eq!(batched.max_batch(), if batches { 4 } else { 1 }, "{film}");
        let images = batched.render_batch(&views).unwrap();
        for (k, (v, image)) in views.iter().zip(&images).enumerate() {
            let (expected, _) = single.render_view_frame(v).unwrap();
            assert_eq!(image.data, expected.data, "{film}, view {k}");
        }
    }
}

#[test]
fn a_batched_march_that_silently_does_nothing_is_an_error() {
    for model in ["Trilinear", "Exact"] {
        let exec = sim(1);
        exec.backend().inject(Fault::KernelSkips {
            device: 0,
            entry: "march".into(),
        });
        let vol = Arc::new(drr::phantom::thorax([30, 28, 24]).mu_from_hu(0.0194));
        let text = march_graph(model, 0.7, 1, "Buffer");
        let g = Arc::new(drr::parse_graph("skips", &text).unwrap());
        let mut r = renderer(&exec, &g, &vol, [20, 24], 4, None);
        let e = r
            .render_batch(&nearby(4, [20, 24]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("silent zeros:"), "{model}: {e}");
    }
}

#[test]
fn batches_of_mixed_detector_sizes_or_none_per_frame_are_refused() {
    let exec = sim(1);
    let vol = Arc::new(drr::phantom::thorax([16, 16, 12]));
    let g = graph("Trilinear", 1, "Auto", "Buffer");
    let mut r = renderer(&exec, &g, &vol, [12, 16], 4, None);
    let mut views = nearby(2, [12, 16]);
    views.extend(nearby(1, [10, 16]));
    let e = r.render_batch(&views).unwrap_err().to_string();
    assert!(e.contains("share one detector size"), "{e}");
    let e = r
        .render_batch_frame(&nearby(5, [12, 16]))
        .err()
        .expect("five views past a frame of four")
        .to_string();
    assert!(e.contains("at most 4"), "{e}");
    let setup = Setup {
        max_detector: [12, 16],
        max_batch: 0,
        ..Setup::default()
    };
    let e = Renderer::with(&exec, g, vol, setup)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("0 views"), "{e}");
}

#[test]
fn a_batch_on_pocl_gives_the_images_of_its_views_one_at_a_time() {
    let Some(exec) = opencl_one() else { return };
    let cpu = sim(1);
    let vol = Arc::new(drr::phantom::thorax([40, 36, 30]));
    let views = nearby(6, [30, 36]);
    // Buffers: the eight-lane kernel (double accumulator); images: the scalar kernel
    // (Kahan-compensated floats, PoCL's software sampler).
    for (model, sampler) in [
        ("Trilinear", "Buffer"),
        ("Exact", "Buffer"),
        ("Nearest", "Buffer"),
        ("Trilinear", "Image"),
    ] {
        for bricks in [1, 3] {
            let g = graph(model, bricks, "Auto", sampler);
            let mut batched = renderer(&exec, &g, &vol, [30, 36], 6, None);
            let mut single = renderer(&exec, &g, &vol, [30, 36], 1, None);
            let what = format!("PoCL {model} {sampler}, {bricks} bricks");
            let lit = batch_equals_one_by_one(&mut batched, &mut single, &views, &what);
            assert!(lit.iter().all(|l| *l), "{what}");
            // The same batch through the CPU reference kernels: the buffer kernels take the
            // same f32 steps in the same order (1e-6 relative), PoCL's sampler interpolates in
            // float too (1e-5), as opencl_vs_cpu.rs.
            let mut reference = renderer(&cpu, &g, &vol, [30, 36], 6, None);
            let expected = reference.render_batch(&views).unwrap();
            let got = batched.render_batch(&views).unwrap();
            let tol = if sampler == "Buffer" { 1e-6 } else { 1e-5 };
            for (k, (a, b)) in got.iter().zip(&expected).enumerate() {
                let rel = max_abs_diff(a, b) / b.max().abs().max(1e-30);
                assert!(
                    rel <= tol,
                    "{what}: view {k} differs from the CPU reference by {rel:e}"
                );
            }
        }
    }
}

#[test]
fn a_batch_on_two_pocl_devices_gives_the_images_of_its_views_one_at_a_time() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = opencl() else { return };
    assert!(exec.devices().len() >= 2, "two PoCL devices expected");
    let devices = exec.devices()[..2].to_vec();
    let vol = Arc::new(drr::phantom::thorax([40, 36, 30]));
    let views = nearby(5, [30, 36]);
    for model in ["Trilinear", "Exact"] {
        for sum_on in ["Auto", "Host"] {
            let g = graph(model, 1, sum_on, "Buffer");
            let mut batched = renderer(&exec, &g, &vol, [30, 36], 5, Some(&devices));
            let mut single = renderer(&exec, &g, &vol, [30, 36], 1, Some(&devices));
            assert_eq!(batched.plan().parts.len(), 2);
            let what = format!("two PoCL devices, {model}, sum on {sum_on}");
            batch_equals_one_by_one(&mut batched, &mut single, &views, &what);
            // Two frames in flight over batches.
            let mut n = 0;
            batched
                .render_batches(
                    &[views.clone(), views.clone()].concat(),
                    |first, images, _| {
                        for (k, image) in images.iter().enumerate() {
                            let v = &views[(first + k) % views.len()];
                            assert_eq!(image.data, single.render_view_frame(v).unwrap().0.data);
                            n += 1;
                        }
                        Ok(())
                    },
                )
                .unwrap();
            assert_eq!(n, 10);
        }
    }
}
