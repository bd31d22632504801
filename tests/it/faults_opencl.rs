//! Faults on real OpenCL devices: two PoCL devices (POCL_DEVICES="pthread pthread", which PoCL
//! reads once, so each test that opens OpenCL runs in a process of its own: common::child). A
//! kernel that does not build names its file, line and device; lost devices, memory that runs
//! out, failing kernels and kernels that silently do nothing are injected through the
//! backend's fault hook (the `DRR_FAULT` syntax, also tested through the `drr` binary).
//! Recovered images are compared with what the surviving device renders on its own.

use crate::common::binary::{drr_command, read_npy};
use crate::common::*;

use std::path::Path;
use std::sync::{Arc, Mutex};

use drr::engine::backend::opencl::{FaultKind, InjectedFault, OpenClBackend};
use drr::engine::{Backend, BackendError, DeviceId, Executor, KernelDef, ProgramSource};
use drr::{ConeBeam, DrrError, Renderer, Setup, Warning};

fn skip_opencl() -> bool {
    std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1")
}

/// Both PoCL devices, with `faults` injected; in a test that began with
/// `in_child!(TWO_POCL_DEVICES)`.
fn two_devices(faults: &[&str]) -> Option<Executor<OpenClBackend>> {
    let faults = faults
        .iter()
        .flat_map(|f| InjectedFault::parse_list(f).unwrap())
        .collect();
    // One open at a time: concurrent first calls into the ICD loader can miss PoCL's devices.
    static OPEN: Mutex<()> = Mutex::new(());
    let opened = {
        let _one = OPEN.lock().unwrap_or_else(|e| e.into_inner());
        OpenClBackend::open_with_faults(&|_| true, faults)
    };
    match opened {
        Ok(b) => {
            assert!(
                b.devices().len() >= 2,
                "POCL_DEVICES=\"pthread pthread\" should give two devices"
            );
            Some(Executor::new(b))
        }
        Err(e) if skip_opencl() => {
            eprintln!("skipped (DRR_SKIP_OPENCL=1): {e}");
            None
        }
        Err(e) => panic!(
            "no OpenCL device ({e}); install pocl-opencl-icd, or set DRR_SKIP_OPENCL=1 to skip"
        ),
    }
}

fn graph() -> Arc<drr::DrrGraph> {
    Arc::new(drr::parse_graph("default", drr::DEFAULT_GRAPH).unwrap())
}

fn vol() -> Arc<drr::Volume> {
    Arc::new(drr::phantom::thorax([40, 36, 30]))
}

fn view() -> drr::Projection {
    ConeBeam {
        dim: [48, 56],
        gantry_angle_deg: 60.0,
        ..ConeBeam::default()
    }
    .projection()
}

/// Both devices with equal weights (calibration would move the split with timing noise),
/// reporting `memory_bytes` when given.
fn setup_on(
    exec: &Executor<OpenClBackend>,
    memory_bytes: Option<u64>,
) -> Vec<drr::engine::DeviceInfo> {
    let mut d = exec.devices()[..2].to_vec();
    if let Some(m) = memory_bytes {
        d.iter_mut().for_each(|d| d.global_mem_bytes = m);
    }
    d
}

fn renderer(
    exec: &Executor<OpenClBackend>,
    devices: &[drr::engine::DeviceInfo],
) -> Result<Renderer<OpenClBackend>, DrrError> {
    let s = Setup {
        max_detector: [48, 56],
        devices: Some(devices),
        weights: Some(vec![1.0; devices.len()]),
        ..Setup::default()
    };
    Renderer::with(exec, graph(), vol(), s)
}

static BROKEN_CL: ProgramSource = ProgramSource {
    file: "broken.cl",
    text: "__kernel void broken(__global float* x) {\n    x[0] = 1.0f\n}\n",
};
static BROKEN: KernelDef = KernelDef {
    program: &BROKEN_CL,
    entry: "broken",
    cpu: |_| Ok(()),
};

#[test]
fn a_kernel_that_fails_to_build_names_its_file_line_and_device() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = two_devices(&[]) else { return };
    let e = exec
        .backend()
        .build(DeviceId(1), &BROKEN, &[])
        .expect_err("a missing ';' does not build");
    let BackendError::Build { file, device, log } = &e else {
        panic!("{e}")
    };
    assert_eq!(file, "broken.cl");
    let name = &exec.devices()[1].name;
    assert!(
        device.starts_with("cpu1") && device.contains(name.as_str()),
        "{device}"
    );
    // The compiler's own message, at the line the #line label gives.
    assert!(log.contains("broken.cl:2:"), "{log}");
    let msg = e.to_string();
    assert!(
        msg.starts_with("kernel broken.cl failed to build on cpu1 (")
            && msg.contains("broken.cl:2:"),
        "{msg}"
    );
    // Every kernel drr ships builds with its defaults on this device.
    for k in drr::kernels::ALL {
        exec.backend()
            .build(DeviceId(1), k, &[])
            .unwrap_or_else(|e| panic!("{k:?}: {e}"));
    }
}

#[test]
fn a_device_lost_mid_run_is_planned_around_and_the_frame_rendered_again() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    // cpu1 is lost at its second march launch: in the second frame.
    let Some(exec) = two_devices(&["device=1,lost,kernel=march,after=1"]) else {
        return;
    };
    let both = setup_on(&exec, None);
    let mut r = renderer(&exec, &both).unwrap();
    r.render(&view()).unwrap();
    assert!(r.warnings().is_empty(), "{:?}", r.warnings());
    let after = r.render(&view()).unwrap();
    assert!(
        matches!(r.warnings(), [Warning::DeviceLost { device, remaining, .. }] if device == "cpu1" && remaining == &["cpu0".to_string()]),
        "{:?}",
        r.warnings()
    );
    assert!(r.plan().parts.iter().all(|p| p.device == DeviceId(0)));
    // What cpu0 renders on its own, bit for bit.
    let mut survivor = renderer(&exec, &both[..1]).unwrap();
    let expected = survivor.render(&view()).unwrap();
    assert!(expected.max() > 0.0);
    assert_eq!(after.data, expected.data);
}

#[test]
fn memory_that_runs_out_in_setup_moves_bricks_to_the_other_device() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    // Each device says it has 400 kB; cpu1 really gives 80 kB, less than half the 173 kB volume.
    let Some(exec) = two_devices(&["device=1,oom=80000"]) else {
        return;
    };
    let mut r = renderer(&exec, &setup_on(&exec, Some(400_000))).unwrap();
    assert!(
        r.warnings()
            .iter()
            .any(|w| matches!(w, Warning::OutOfMemory { device, .. } if device == "cpu1")),
        "{:?}",
        r.warnings()
    );
    let on: Vec<usize> = r.plan().parts.iter().map(|p| p.device.0).collect();
    assert_eq!(on, vec![0, 1], "{}", r.plan());
    assert!(exec.backend().allocated_bytes(DeviceId(1)) <= 80_000);
    let img = r.render(&view()).unwrap();
    let one = exec.devices()[..1].to_vec();
    let expected = renderer(&exec, &one).unwrap().render(&view()).unwrap();
    // Re-planned bricks change the summation order only: 4 n ulp of the maximum for n bricks
    // (tests/it/decomposition.rs).
    let tol = 4.0 * 2.0 * f32::EPSILON * expected.max();
    assert!(
        max_abs_diff(&img, &expected) <= tol,
        "{} > {tol}",
        max_abs_diff(&img, &expected)
    );
}

#[test]
fn memory_that_fits_nowhere_is_an_error_naming_devices_and_bytes() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = two_devices(&["device=0,oom=2000; device=1,oom=2000"]) else {
        return;
    };
    let e = renderer(&exec, &setup_on(&exec, None))
        .err()
        .expect("nothing fits in 2 kB");
    let msg = e.to_string();
    assert!(matches!(e, DrrError::NoDeviceLeft(_)), "{msg}");
    assert!(
        msg.contains("cpu0 ran out of memory") && msg.contains("cpu1 ran out of memory"),
        "{msg}"
    );
    assert!(
        msg.contains("CL_MEM_OBJECT_ALLOCATION_FAILURE") && msg.contains(" B on it"),
        "{msg}"
    );
}

#[test]
fn a_march_that_silently_does_nothing_is_an_error() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = two_devices(&["device=1,kernel=march,skip"]) else {
        return;
    };
    let mut r = renderer(&exec, &setup_on(&exec, None)).unwrap();
    // The tile keeps whatever its memory held: zeros if fresh, else stale bytes.
    let msg = r
        .render(&view())
        .expect_err("cpu1's tile was never written")
        .to_string();
    let zeros = msg.starts_with("march[1] on cpu1: silent zeros:") && msg.contains("tile is 0");
    let garbage = msg.starts_with("march[1] on cpu1: implausible tile:");
    assert!(zeros || garbage, "{msg}");
}

#[test]
fn a_failing_march_names_its_instance_and_device() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = two_devices(&["device=1,kernel=march,after=1"]) else {
        return;
    };
    let mut r = renderer(&exec, &setup_on(&exec, None)).unwrap();
    r.render(&view()).unwrap();
    let e = r
        .render(&view())
        .expect_err("the second march on cpu1 fails");
    let DrrError::Run(run) = &e else {
        panic!("{e}")
    };
    assert!(!run.is_cancellation());
    let msg = e.to_string();
    assert!(
        msg.starts_with("march[1] on cpu1: ") && msg.contains("injected by DRR_FAULT"),
        "{msg}"
    );
    assert_eq!(
        r.plan().parts.len(),
        2,
        "a failing kernel is not a lost device: nothing is re-planned"
    );
}

#[test]
fn drr_fault_parses_what_the_readme_shows_and_names_what_it_does_not() {
    let f =
        InjectedFault::parse_list("device=1,kernel=march,after=3; device=0,lost,after=20").unwrap();
    assert_eq!(
        f[0],
        InjectedFault {
            device: 1,
            kind: FaultKind::KernelFails {
                entry: "march".into()
            },
            after: 3
        }
    );
    assert_eq!(
        f[1],
        InjectedFault {
            device: 0,
            kind: FaultKind::Lost { entry: None },
            after: 20
        }
    );
    let f = InjectedFault::parse_list("device=2,oom=1000000").unwrap();
    assert_eq!(
        f[0].kind,
        FaultKind::OutOfMemory {
            limit_bytes: 1_000_000
        }
    );
    for (bad, says) in [
        ("device=1,kernal=march", "unknown key `kernal`"),
        ("kernel=march", "`device` is missing"),
        ("device=x,lost", "`device` needs a whole number"),
        ("device=1,lost,oom=5", "give one of"),
    ] {
        let e = InjectedFault::parse_list(bad).err().unwrap();
        assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
    }
}

/// `drr render` of a small phantom with `env`: (exit code, stderr, image).
fn drr_render(dir: &Path, env: &[(&str, &str)], out: &str) -> (i32, String, Vec<f32>) {
    let mut c = drr_command(
        dir,
        &[
            "render",
            "-o",
            out,
            "--phantom",
            "40 36 30",
            "--dim",
            "48 56",
            "--gantry-angle",
            "60",
        ],
    );
    c.env_remove("DRR_FAULT").envs(env.iter().copied());
    let o = c.output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    let img = if o.status.success() {
        read_npy(&dir.join(out))
    } else {
        Vec::new()
    };
    (o.status.code().unwrap_or(-1), stderr, img)
}

#[test]
fn drr_fault_reaches_the_command_line() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    if two_devices(&[]).is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (code, err, alone) = drr_render(d, &[("POCL_DEVICES", "pthread")], "alone.npy");
    assert_eq!(code, 0, "{err}");
    let lost = [
        ("POCL_DEVICES", "pthread pthread"),
        ("DRR_FAULT", "device=1,lost,kernel=march,after=1"),
    ];
    let (code, err, img) = drr_render(d, &lost, "lost.npy");
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("warning: cpu1 was lost (CL_DEVICE_NOT_AVAILABLE (injected by DRR_FAULT))"),
        "{err}"
    );
    assert_eq!(img, alone, "the survivor renders what one device renders");
    // A mistyped fault is bad input (exit 2), not a reason to fall back to the CPU reference.
    let typo = [
        ("POCL_DEVICES", "pthread pthread"),
        ("DRR_FAULT", "device=1,kernal=march"),
    ];
    let (code, err, _) = drr_render(d, &typo, "typo.npy");
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unknown key `kernal`"), "{err}");
    assert!(!d.join("typo.npy").exists());
    // A fault on a device that was not opened is bad input too.
    let absent = [("POCL_DEVICES", "pthread"), ("DRR_FAULT", "device=1,lost")];
    let (code, err, _) = drr_render(d, &absent, "absent.npy");
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("DRR_FAULT: device 1 does not exist (1 opened)"),
        "{err}"
    );
}
