//! Faults on simulated devices: memory that runs out while bricks are set up, devices lost in
//! the middle of a run, failing kernels, and kernels that silently do nothing. Each recovery is
//! compared with the image the surviving devices render on their own; each error is checked
//! for the instance and device it names. Tolerances as in tests/it/decomposition.rs: re-planned
//! bricks change only the summation order, 4 n ulp of the image maximum for n bricks.

use crate::common::dense::{
    self, VOLUME_BYTES, graph, reference, reference_of, same, sim_devices, view, view_on, vol,
};
use crate::common::*;

use std::sync::Arc;

use drr::brick::{BrickPart, Model};
use drr::engine::Executor;
use drr::engine::backend::sim::{Fault, SimBackend, SimDevice};
use drr::vocab::Solid;
use drr::vocab::guard::witnesses;
use drr::vocab::{Storage, View, tile_rect};
use drr::{ConeBeam, DrrError, Renderer, Setup, Warning};
use proptest::prelude::*;

fn devices(memory: &[u64]) -> Executor<SimBackend> {
    sim_devices(&memory.iter().map(|&m| (1.0, m)).collect::<Vec<_>>())
}

fn setup(weights: &[f64]) -> Setup<'static> {
    Setup {
        weights: Some(weights.to_vec()),
        ..dense::setup()
    }
}

/// The trilinear march split by `decompose` over the devices, ranked by `weights`.
fn renderer(
    exec: &Executor<SimBackend>,
    decompose: &str,
    weights: &[f64],
) -> Result<Renderer<SimBackend>, DrrError> {
    Renderer::with(exec, graph(decompose, "Trilinear"), vol(), setup(weights))
}

fn devices_of(r: &Renderer<SimBackend>) -> Vec<usize> {
    let mut d: Vec<usize> = r.plan().parts.iter().map(|p| p.device.0).collect();
    d.dedup();
    d
}

fn run_error(e: &DrrError) -> &drr::engine::RunError {
    match e {
        DrrError::Run(r) => r,
        other => panic!("expected a run error, got {other}"),
    }
}

#[test]
fn memory_that_runs_out_in_setup_moves_bricks_to_the_other_device() {
    // Both report 400 kB; cpu0 really has 80 kB (other applications hold the rest), less than
    // its half of the 173 kB volume.
    let exec = devices(&[400_000, 400_000]);
    let limit = 80_000;
    exec.backend().inject(Fault::OutOfMemory {
        device: 0,
        limit_bytes: limit,
    });
    let mut r = renderer(&exec, "policy: Auto", &[1.0, 1.0]).unwrap();
    let oom: Vec<&Warning> = r
        .warnings()
        .iter()
        .filter(|w| matches!(w, Warning::OutOfMemory { .. }))
        .collect();
    assert!(!oom.is_empty(), "{:?}", r.warnings());
    let Warning::OutOfMemory {
        device,
        needed_bytes,
        budget_bytes,
        ..
    } = oom[0]
    else {
        unreachable!()
    };
    assert_eq!(device, "cpu0");
    assert!(
        *needed_bytes > limit && *budget_bytes < *needed_bytes,
        "{}",
        oom[0]
    );
    assert!(
        oom[0].to_string().contains("cpu0 ran out of memory"),
        "{}",
        oom[0]
    );
    // Re-planned memory-balanced, still on both devices, within what cpu0 really has.
    assert!(
        r.warnings()
            .iter()
            .any(|w| matches!(w, Warning::PlanFallback { how } if how.contains("memory-balanced"))),
        "{:?}\n{}",
        r.warnings(),
        r.plan()
    );
    assert_eq!(devices_of(&r), vec![0, 1], "{}", r.plan());
    assert!(
        exec.backend().allocated_bytes(0) <= limit,
        "cpu0 holds {} B",
        exec.backend().allocated_bytes(0)
    );
    same(
        &r.render(&view()).unwrap(),
        &reference(),
        r.plan().parts.len(),
    );
}

#[test]
fn memory_that_runs_out_on_every_device_streams_the_bricks() {
    // 60 kB each really, 120 kB together: less than the 173 kB volume, which only streaming
    // fits. (A small detector: every streamed brick keeps a tile of it.)
    let limit = 60_000;
    let exec = devices(&[1 << 30, 1 << 30]);
    for d in 0..2 {
        exec.backend().inject(Fault::OutOfMemory {
            device: d,
            limit_bytes: limit,
        });
    }
    let p = view_on([16, 18]);
    let s = Setup {
        max_detector: [16, 18],
        weights: Some(vec![1.0, 1.0]),
        ..Setup::default()
    };
    let mut r = Renderer::with(&exec, graph("policy: Auto", "Trilinear"), vol(), s).unwrap();
    assert_eq!(r.plan().stream_slots, Some(2), "{}", r.plan());
    assert!(
        r.warnings()
            .iter()
            .filter(|w| matches!(w, Warning::OutOfMemory { .. }))
            .count()
            >= 2,
        "{:?}",
        r.warnings()
    );
    let expected = reference_of(&p);
    same(&r.render(&p).unwrap(), &expected, r.plan().parts.len());
    for d in 0..2 {
        assert!(exec.backend().allocated_bytes(d) <= limit);
    }
}

#[test]
fn a_fixed_policy_that_no_longer_fits_leaves_the_device_out() {
    let exec = devices(&[1 << 30, 1 << 30]);
    exec.backend().inject(Fault::OutOfMemory {
        device: 0,
        limit_bytes: 30_000,
    });
    let mut r = renderer(&exec, "policy: Equal", &[1.0, 1.0]).unwrap();
    assert!(
        r.warnings().iter().any(
            |w| matches!(w, Warning::DeviceDropped { device, remaining, .. }
            if device == "cpu0" && remaining == &["cpu1".to_string()])
        ),
        "{:?}",
        r.warnings()
    );
    assert_eq!(devices_of(&r), vec![1]);
    // The image cpu1 renders on its own, bit for bit: the same single brick.
    let alone = exec.devices()[1..].to_vec();
    let s = Setup {
        devices: Some(&alone),
        ..setup(&[1.0])
    };
    let mut survivor =
        Renderer::with(&exec, graph("policy: Equal", "Trilinear"), vol(), s).unwrap();
    assert_eq!(
        r.render(&view()).unwrap().data,
        survivor.render(&view()).unwrap().data
    );
}

#[test]
fn nothing_fits_names_every_device_and_the_bytes_needed() {
    let exec = devices(&[1 << 30, 1 << 30]);
    for d in 0..2 {
        exec.backend().inject(Fault::OutOfMemory {
            device: d,
            limit_bytes: 2_000,
        });
    }
    let e = renderer(&exec, "policy: Auto", &[1.0, 1.0]).err().unwrap();
    let DrrError::NoDeviceLeft(failures) = &e else {
        panic!("{e}")
    };
    let msg = e.to_string();
    for d in ["cpu0", "cpu1"] {
        assert!(
            failures
                .iter()
                .any(|f| f.starts_with(d) && f.contains("out of memory")),
            "{msg}"
        );
    }
    assert!(
        msg.contains("the plan needed") && msg.contains(" B on it"),
        "{msg}"
    );
}

#[test]
fn a_plan_time_fallback_is_a_warning() {
    // Load-balanced by speed would put 3/4 on the small device, which cannot hold it.
    let exec = drr::open_simulated(vec![
        SimDevice::cpu("small")
            .speed(3.0)
            .memory(VOLUME_BYTES / 2)
            .context(0),
        SimDevice::cpu("large").memory(4 * VOLUME_BYTES).context(0),
    ]);
    let r = renderer(&exec, "policy: Auto", &[3.0, 1.0]).unwrap();
    let w = r.warnings();
    assert!(
        matches!(w, [Warning::PlanFallback { how }] if how.contains("memory-balanced")),
        "{w:?}"
    );
    assert!(
        r.plan()
            .to_string()
            .contains("fallback: bricks memory-balanced"),
        "{}",
        r.plan()
    );
    // A layout that fits as asked says nothing.
    let exec = devices(&[1 << 30, 1 << 30]);
    let r = renderer(&exec, "policy: Auto", &[3.0, 1.0]).unwrap();
    assert!(r.warnings().is_empty(), "{:?}", r.warnings());
}

#[test]
fn a_device_lost_mid_run_is_planned_around_and_the_frame_rendered_again() {
    for model in ["Trilinear", "Exact"] {
        let exec = devices(&[1 << 30, 1 << 30]);
        let g = graph("policy: Auto", model);
        let mut r = Renderer::with(&exec, g.clone(), vol(), setup(&[1.0, 1.0])).unwrap();
        let before = r.render(&view()).unwrap();
        assert_eq!(devices_of(&r), vec![0, 1]);
        // cpu1 takes one more command (its march), then is gone: its tile never arrives.
        exec.backend().inject(Fault::DeviceLost {
            device: 1,
            after: 1,
        });
        let (after, frame) = r.render_frame(&view()).unwrap();
        assert_eq!(devices_of(&r), vec![0]);
        let lost: Vec<&Warning> = r
            .warnings()
            .iter()
            .filter(|w| matches!(w, Warning::DeviceLost { .. }))
            .collect();
        assert!(
            matches!(lost[..], [Warning::DeviceLost { device, remaining, .. }] if device == "cpu1" && remaining == &["cpu0".to_string()]),
            "{:?}",
            r.warnings()
        );
        // The frame was rendered again on cpu0 alone: no command of it ran on cpu1.
        assert!(frame.records.iter().all(
            |c| c.queue.placement() != drr::engine::Placement::Device(drr::engine::DeviceId(1))
        ));
        let alone = exec.devices()[..1].to_vec();
        let mut survivor = Renderer::with(
            &exec,
            g,
            vol(),
            Setup {
                devices: Some(&alone),
                ..setup(&[1.0])
            },
        )
        .unwrap();
        let expected = survivor.render(&view()).unwrap();
        assert_eq!(
            after.data, expected.data,
            "{model}: the survivor's own image, bit for bit"
        );
        same(&after, &before, 2);
        // And it goes on rendering.
        assert_eq!(r.render(&view()).unwrap().data, expected.data);
    }
}

#[test]
fn a_device_lost_during_setup_is_left_out() {
    let exec = devices(&[1 << 30, 1 << 30]);
    exec.backend().inject(Fault::DeviceLost {
        device: 0,
        after: 2,
    });
    let mut r = renderer(&exec, "policy: Auto", &[1.0, 1.0]).unwrap();
    assert_eq!(devices_of(&r), vec![1]);
    assert!(
        r.warnings()
            .iter()
            .any(|w| matches!(w, Warning::DeviceLost { device, .. } if device == "cpu0"))
    );
    same(&r.render(&view()).unwrap(), &reference(), 1);
}

#[test]
fn losing_every_device_is_an_error_that_says_so() {
    let exec = devices(&[1 << 30, 1 << 30]);
    let mut r = renderer(&exec, "policy: Auto", &[1.0, 1.0]).unwrap();
    exec.backend().inject(Fault::DeviceLost {
        device: 0,
        after: 0,
    });
    exec.backend().inject(Fault::DeviceLost {
        device: 1,
        after: 0,
    });
    let e = r.render(&view()).err().unwrap();
    let msg = e.to_string();
    assert!(matches!(e, DrrError::NoDeviceLeft(_)), "{msg}");
    assert!(
        msg.contains("cpu0 was lost") && msg.contains("cpu1 was lost"),
        "{msg}"
    );
}

#[test]
fn a_failing_march_names_its_instance_and_device_and_is_not_planned_around() {
    for late in [false, true] {
        let exec = devices(&[1 << 30, 1 << 30]);
        let mut r = renderer(&exec, "policy: Equal", &[1.0, 1.0]).unwrap();
        exec.backend().inject(Fault::KernelFails {
            device: 1,
            entry: "march".into(),
            late,
        });
        let clocks = [0, 1].map(|d| exec.backend().clock_ns(d));
        let e = r.render(&view()).err().unwrap();
        if !late {
            // The march failed to enqueue, and its successor on cpu1 (the download of its tile)
            // was cancelled: only its predecessor ran there, the upload of the frame's rays
            // (128 bytes: a few simulated ns, where the tile's download takes hundreds). cpu0's
            // march did.
            let ran_ns = exec.backend().clock_ns(1) - clocks[1];
            assert!(
                ran_ns <= 16,
                "a successor of the failed march ran: cpu1 busy {ran_ns} ns"
            );
            assert!(exec.backend().clock_ns(0) > clocks[0]);
        }
        let run = run_error(&e);
        assert!(
            !run.is_cancellation(),
            "late = {late}: the failure itself is reported: {run}"
        );
        let msg = e.to_string();
        assert!(
            msg.starts_with("march[1] on cpu1: ") && msg.contains("simulated failure"),
            "late = {late}: {msg}"
        );
        // A kernel failure is not a lost device: nothing was re-planned, and with the fault
        // gone the next frame renders.
        assert_eq!(devices_of(&r), vec![0, 1]);
        assert!(r.warnings().is_empty());
        exec.backend().clear_faults();
        same(&r.render(&view()).unwrap(), &reference(), 2);
    }
}

#[test]
fn a_march_that_silently_does_nothing_is_an_error_not_an_image() {
    for model in ["Trilinear", "Nearest", "Exact"] {
        let exec = devices(&[1 << 30, 1 << 30]);
        // (Also CPUs' march_lanes, which these simulated CPUs run.)
        exec.backend().inject(Fault::KernelSkips {
            device: 1,
            entry: "march".into(),
        });
        let mut r = Renderer::with(
            &exec,
            graph("policy: Equal", model),
            vol(),
            setup(&[1.0, 1.0]),
        )
        .unwrap();
        let e = r.render(&view()).err().unwrap();
        let msg = e.to_string();
        assert!(
            matches!(run_error(&e), drr::engine::RunError::Check { .. }),
            "{msg}"
        );
        assert!(
            msg.starts_with("march[1] on cpu1: silent zeros:"),
            "{model}: {msg}"
        );
        assert!(
            msg.contains("the whole") && msg.contains("tile is 0"),
            "{model}: {msg}"
        );
    }
}

#[test]
fn a_march_that_does_nothing_is_caught_when_its_tiles_are_added_on_the_device() {
    // One device, two bricks: the tiles are added there and only the image reaches the host,
    // so the witnesses' pixels come back on their own.
    for model in ["Trilinear", "Exact"] {
        let exec = devices(&[1 << 30]);
        let renderer = || {
            Renderer::with(
                &exec,
                graph("policy: Equal, bricks_per_device: 2", model),
                vol(),
                setup(&[1.0]),
            )
            .unwrap()
        };
        let mut r = renderer();
        let sum = r.plan().instances.iter().find(|i| i.label == "sum");
        assert_eq!(
            sum.map(|i| i.placement),
            Some(drr::engine::Placement::Device(drr::engine::DeviceId(0))),
            "{}",
            r.plan()
        );
        // Fine first: the witnesses of a correct render are not zero.
        let image = r.render(&view()).unwrap();
        if model == "Trilinear" {
            same(&image, &reference(), 2);
        }
        drop(r);
        exec.backend().inject(Fault::KernelSkips {
            device: 0,
            entry: "march".into(),
        });
        // (A fresh renderer's tiles hold zeros; the old one's would hold the last frame.)
        let mut fresh = renderer();
        let e = fresh.render(&view()).err().unwrap();
        assert!(
            matches!(run_error(&e), drr::engine::RunError::Check { .. }),
            "{e}"
        );
        let msg = e.to_string();
        assert!(
            msg.starts_with("march[0] on cpu0: silent zeros:")
                && msg.contains("the tile stayed on its device"),
            "{model}: {msg}"
        );
    }
}

#[test]
fn zero_tiles_the_view_cannot_see_into_are_not_errors() {
    // A dense box in a corner of the upper brick (z 15..30; it holds whole occupancy blocks,
    // so they are solid), the rest of that brick air, and a slab in the lower brick. A narrow
    // detector sees a band of the upper brick that misses the box, so that brick's tile is
    // legitimately zero. Skipping its march then changes nothing, and must not be an error.
    let v = volume([40, 36, 30], [1.0; 3], [-20.0, -18.0, -15.0], |x, y, z| {
        let cube = x >= 31 && y >= 23 && z >= 21;
        let slab = z < 10;
        if cube || slab { 0.02 } else { 0.0 }
    });
    let band = ConeBeam {
        sad_mm: 300.0,
        sid_mm: 500.0,
        dim: [30, 8],
        detector_size_mm: [100.0, 10.0],
        gantry_angle_deg: 0.0,
        ..ConeBeam::default()
    }
    .projection();
    let g = graph("policy: Equal, axis: Z", "Trilinear");
    let s = Setup {
        max_detector: [30, 8],
        weights: Some(vec![1.0, 1.0]),
        ..Setup::default()
    };
    let exec = devices(&[1 << 30, 1 << 30]);
    let mut r = Renderer::with(&exec, g.clone(), v.clone(), s).unwrap();
    let (img, frame) = r.render_frame(&band).unwrap();
    assert!(
        frame
            .records
            .iter()
            .any(|c| c.label == "march[1]" && drr::calibration::is_march(&c.what)),
        "the upper brick is marched"
    );
    assert!(img.max() > 0.0, "the slab is seen");
    // Its tile has no witness: the cube projects off this detector.
    let part = &r.plan().parts[1].info;
    let solid = solid_of(&v, part, Storage::F32).expect("the cube is solid");
    let rect = tile_rect(&part.grid, &part.brick, Model::Trilinear, &View::new(band)).unwrap();
    assert!(
        witnesses(
            part,
            Model::Trilinear,
            0.7,
            &View::new(band),
            rect,
            &solid,
            0
        )
        .is_empty()
    );

    let exec = devices(&[1 << 30, 1 << 30]);
    exec.backend().inject(Fault::KernelSkips {
        device: 1,
        entry: "march".into(),
    });
    let s = Setup {
        max_detector: [30, 8],
        weights: Some(vec![1.0, 1.0]),
        ..Setup::default()
    };
    let mut skipped = Renderer::with(&exec, g, v, s).unwrap();
    assert_eq!(skipped.render(&band).unwrap().data, img.data);
}

#[test]
fn bricks_that_may_legitimately_sum_to_zero_are_not_guarded() {
    // Sparse voxels can fall between rays; mixed signs can cancel: neither has solid blocks.
    let sparse = volume([24, 24, 24], [1.0; 3], [-12.0; 3], |x, y, z| {
        if x % 4 == 0 && y % 4 == 0 && z % 4 == 0 {
            1.0
        } else {
            0.0
        }
    });
    let signed = volume([24, 24, 24], [1.0; 3], [-12.0; 3], |x, _, _| {
        if x % 2 == 0 { 0.5 } else { -0.5 }
    });
    for v in [sparse, signed] {
        let exec = sim(1);
        let r = Renderer::new(
            &exec,
            graph("policy: Equal", "Trilinear"),
            v.clone(),
            [8, 8],
        )
        .unwrap();
        let part = &r.plan().parts[0].info;
        assert_eq!(solid_of(&v, part, Storage::F32), None);
    }
}

/// The solid blocks of a brick, as setup finds them, from the host's copy of the voxels.
fn solid_of(v: &drr::Volume, part: &BrickPart, storage: Storage) -> Option<Solid> {
    let dims = part.brick.stored_dims();
    let voxels = part.brick.extract(v);
    let nb = dims.map(|d| d.div_ceil(8));
    let mins = drr::kernels::guard::block_min(&voxels, dims, nb, 3);
    let neg: Vec<f32> = voxels.iter().map(|x| -x.abs()).collect();
    let occ: Vec<f32> = drr::kernels::guard::block_min(&neg, dims, nb, 3)
        .iter()
        .map(|m| -m)
        .collect();
    Solid::find(&mins, &occ, nb, storage)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 40, ..ProptestConfig::default() })]

    /// Witness pixels are never zero in a correct render (the guard cannot fire falsely), and
    /// there are witnesses to check. One brick, so its tile is the image.
    #[test]
    fn witness_pixels_are_nonzero_in_correct_renders(
        dims in (8usize..30, 8usize..30, 8usize..30),
        holes in 0u32..4,
        model in prop_oneof![Just(Model::Trilinear), Just(Model::Nearest), Just(Model::Exact)],
        step in 0.2f32..1.9,
        angle in 0.0f64..360.0,
        tilt in -0.5f64..0.5,
        parallel in any::<bool>(),
        storage in prop_oneof![Just(Storage::F32), Just(Storage::I16), Just(Storage::F16)],
    ) {
        let dims = [dims.0, dims.1, dims.2];
        // Positive blocks with air holes punched in (the holes' blocks are not solid).
        let v = volume(dims, [0.9, 1.1, 1.3], [-10.0, -12.0, -14.0], |x, y, z| {
            let hole = holes > 0 && (x / 5 + y / 7 + z / 3) % (holes as usize + 1) == 0;
            if hole { 0.0 } else { 0.005 + 0.001 * ((x * 7 + y * 3 + z) % 11) as f32 }
        });
        let sd = match storage { Storage::F32 => "F32", Storage::I16 => "I16", Storage::F16 => "F16" };
        let m = match model { Model::Trilinear => "Trilinear", Model::Nearest => "Nearest", Model::Exact => "Exact" };
        let text = format!(
            r#"(version: 1, nodes: {{ "split": Decompose(policy: Equal),
                "march": RayMarch(model: {m}, step_voxels: {step}, storage: {sd}), "sum": Composite() }},
                edges: [("split", "march"), ("march", "sum")])"#
        );
        let g = Arc::new(drr::parse_graph("witness", &text).unwrap());
        let cone = ConeBeam {
            sad_mm: 120.0,
            sid_mm: 200.0,
            dim: [24, 28],
            detector_size_mm: [90.0, 100.0],
            gantry_angle_deg: angle,
            nrm: None,
            vup: [tilt, 0.0, 1.0],
            parallel,
            ..ConeBeam::default()
        };
        let p = cone.projection();
        let exec = sim(1);
        let mut r = Renderer::new(&exec, g, v.clone(), [24, 28]).unwrap();
        // The renderer checks its own witnesses: a false alarm fails here.
        let img = r.render(&p).unwrap();
        let part = &r.plan().parts[0].info;
        let view = View::new(p);
        let solid = solid_of(&v, part, storage);
        let rect = tile_rect(&part.grid, &part.brick, model, &view);
        if let (Some(solid), Some(rect)) = (solid, rect) {
            let w = witnesses(part, model, step, &view, rect, &solid, 0);
            for w in &w {
                prop_assert!(img.at(w.row, w.col) > 0.0, "{w:?} is zero");
            }
            prop_assert!(!w.is_empty() || holes > 0 || dims.iter().any(|&d| d < 12), "no witness in a dense volume");
        }
    }
}
