//! Placement invariance on real OpenCL: one PoCL device, two (`POCL_DEVICES="pthread pthread"`),
//! two with limited memory (`POCL_MEMORY_LIMIT=1` with a small brick budget, forcing the
//! streamed path), two with one thread each (`POCL_MAX_PTHREAD_COUNT=1`), and two with two
//! compute queues each (`placement: (compute_queues: 2)`, several bricks a device): every run renders
//! the image of one device holding one brick, within 4 n ulp of the image maximum for n bricks
//! (summation order; see tests/it/decomposition.rs). Each run is its own process, as PoCL reads the
//! environment once.

use crate::common::binary::{drr_command, read_npy};
use std::path::Path;

fn graph(dir: &Path, name: &str, decompose: &str) -> String {
    let text = format!(
        r#"(version: 1, nodes: {{
            "split": Decompose({decompose}),
            "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194)]),
            "march": RayMarch(model: Trilinear, step_voxels: 0.5),
            "sum": Composite(),
        }}, edges: [("split", "mu"), ("mu", "march"), ("march", "sum")])"#
    );
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// As `graph`, with two compute queues per device.
fn graph_two_queues(dir: &Path, name: &str, decompose: &str) -> String {
    let p = graph(dir, name, decompose);
    let text = std::fs::read_to_string(&p).unwrap().replacen(
        "(version: 1,",
        "(version: 1, placement: (compute_queues: 2),",
        1,
    );
    std::fs::write(&p, text).unwrap();
    p
}

/// Renders with `env`; returns the image and what drr printed.
fn run(dir: &Path, env: &[(&str, &str)], graph: &str, out: &str) -> (Vec<f32>, String) {
    let mut c = drr_command(
        dir,
        &[
            "render",
            graph,
            "--plan",
            "-o",
            out,
            "--phantom",
            "64 64 48",
            "--dim",
            "48 56",
            "--gantry-angle",
            "50",
        ],
    );
    c.envs(env.iter().copied());
    let o = c.output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        if err.contains("no OpenCL platform")
            && std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1")
        {
            return (Vec::new(), String::new());
        }
        panic!("drr failed with {env:?}: {err}");
    }
    assert!(
        !stdout.contains("CPU reference: no OpenCL")
            || std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1"),
        "OpenCL is required: {stdout}"
    );
    (read_npy(&dir.join(out)), stdout)
}

#[test]
fn every_pocl_device_mix_renders_the_same_image() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let one = graph(d, "one.ron", "policy: Equal");
    let auto = graph(d, "auto.ron", "policy: Auto");
    // 0.03% of a 1 GiB limit: 322 kB per device, 644 kB together, less than the 786 kB volume.
    let tight = graph(d, "tight.ron", "policy: Auto, memory_fraction: 0.0003");
    let three = graph_two_queues(d, "three.ron", "policy: Auto, bricks_per_device: 3");
    let tight_two = graph_two_queues(d, "tight2.ron", "policy: Auto, memory_fraction: 0.0003");
    let (base, _) = run(d, &[("POCL_DEVICES", "pthread")], &one, "base.npy");
    if base.is_empty() {
        eprintln!("skipped (DRR_SKIP_OPENCL=1): no OpenCL platform");
        return;
    }
    let max = base.iter().copied().fold(0f32, f32::max);
    assert!(max > 1.0);
    type Case<'a> = (&'a str, &'a [(&'a str, &'a str)], &'a str);
    let cases: [Case; 5] = [
        (
            "two devices, load-balanced",
            &[("POCL_DEVICES", "pthread pthread")],
            &auto,
        ),
        (
            "two devices, 1 GiB each, streamed",
            &[
                ("POCL_DEVICES", "pthread pthread"),
                ("POCL_MEMORY_LIMIT", "1"),
            ],
            &tight,
        ),
        (
            "two devices of one thread",
            &[
                ("POCL_DEVICES", "pthread pthread"),
                ("POCL_MAX_PTHREAD_COUNT", "1"),
            ],
            &auto,
        ),
        (
            "two devices, three bricks each on two compute queues",
            &[("POCL_DEVICES", "pthread pthread")],
            &three,
        ),
        (
            "two devices, 1 GiB each, streamed on two compute queues",
            &[
                ("POCL_DEVICES", "pthread pthread"),
                ("POCL_MEMORY_LIMIT", "1"),
            ],
            &tight_two,
        ),
    ];
    for (i, (what, env, g)) in cases.iter().enumerate() {
        let (img, stdout) = run(d, env, g, &format!("c{i}.npy"));
        let bricks = stdout
            .lines()
            .filter(|l| l.trim_start().starts_with("part "))
            .count();
        assert!(
            bricks >= 2,
            "{what}: expected bricks on two devices: {stdout}"
        );
        if what.contains("compute queues") {
            // Every device's second part marches on its second queue.
            assert!(
                stdout.contains("on cpu0 q1") && stdout.contains("on cpu1 q1"),
                "{what}: {stdout}"
            );
            assert!(
                stdout.contains("compute queues: 2 per device (placement)"),
                "{what}: {stdout}"
            );
        }
        if what.contains("streamed") {
            assert!(
                stdout.contains("streamed: 2 slot(s) per device"),
                "{what}: {stdout}"
            );
        }
        let diff = img
            .iter()
            .zip(&base)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let tol = 4.0 * bricks as f32 * f32::EPSILON * max;
        assert!(
            diff <= tol,
            "{what}: differs from one device by {diff} (tolerance {tol})"
        );
    }
}
