//! `mpirun -np 2` and `-np 3` over loopback (`--oversubscribe`, root allowed) on the built
//! `drr`: every balancing policy, batches, both compositing schemes, the merged trace, partial
//! reads, and a rank that fails, hangs or exits. Each rank sees one PoCL device (one thread:
//! `POCL_MAX_PTHREAD_COUNT=1`); the reference is one process with as many PoCL devices
//! (`POCL_DEVICES="pthread pthread ..."`), so the layouts are the same.
//!
//! Tolerance: with one brick per rank a cluster adds the same tiles in the same order as one
//! process. Equal and MemoryBalanced layouts depend only on the devices, so the images are
//! equal bit for bit; the other policies size bricks by calibration renders, whose timings
//! differ from run to run, which moves the cuts and regroups the sums: within 4 n ulp of the
//! image maximum for n bricks (float summation order, as in tests/it/pocl_envs.rs).
#![cfg(feature = "mpi")]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

// The integration tests' helpers for drr's files (a module of this binary too).
#[path = "it/common/binary.rs"]
#[allow(dead_code)]
mod binary;
use binary::read_npy;

/// One mpirun at a time: they share two cores.
static SERIAL: Mutex<()> = Mutex::new(());

struct Out {
    ok: bool,
    code: Option<i32>,
    stdout: String,
    stderr: String,
    took: Duration,
}

/// Runs `cmd` in `dir`, its output in files; fails the test after `limit` (a hang).
fn run(mut cmd: Command, dir: &Path, limit: Duration) -> Out {
    let (o, e) = (dir.join("stdout.txt"), dir.join("stderr.txt"));
    cmd.current_dir(dir)
        .env("POCL_MAX_PTHREAD_COUNT", "1")
        // Containers often forbid the cross-process copies of Open MPI's shared-memory transport.
        .env("OMPI_MCA_btl_vader_single_copy_mechanism", "none")
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&o).unwrap())
        .stderr(std::fs::File::create(&e).unwrap());
    let t0 = Instant::now();
    let mut child = cmd
        .spawn()
        .unwrap_or_else(|err| panic!("cannot start {cmd:?}: {err} (install openmpi-bin)"));
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > limit {
            // SIGTERM first: mpirun then ends its ranks (SIGKILL would leave them running).
            let _ = Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status();
            let t1 = Instant::now();
            while child.try_wait().unwrap().is_none() && t1.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "{cmd:?} still running after {limit:?}:\n{}\n{}",
                std::fs::read_to_string(&o).unwrap_or_default(),
                std::fs::read_to_string(&e).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    Out {
        ok: status.success(),
        code: status.code(),
        stdout: std::fs::read_to_string(&o).unwrap_or_default(),
        stderr: std::fs::read_to_string(&e).unwrap_or_default(),
        took: t0.elapsed(),
    }
}

fn drr_bin() -> &'static str {
    env!("CARGO_BIN_EXE_drr")
}

fn mpirun(np: usize, env: &[(&str, &str)], args: &[&str]) -> Command {
    let mut c = Command::new("mpirun");
    c.args([
        "--oversubscribe",
        "--allow-run-as-root",
        "--bind-to",
        "none",
        "-np",
        &np.to_string(),
    ]);
    for (k, v) in env {
        c.env(k, v);
        c.args(["-x", k]);
    }
    c.arg(drr_bin()).args(args);
    c
}

fn single(devices: usize, args: &[&str]) -> Command {
    let mut c = Command::new(drr_bin());
    c.env("POCL_DEVICES", vec!["pthread"; devices].join(" "))
        .args(args);
    c
}

fn graph(dir: &Path, name: &str, decompose: &str) -> String {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/graphs/default.ron"))
        .unwrap()
        .replace(
            "Decompose(bricks_per_device: 1)",
            &format!("Decompose({decompose})"),
        );
    assert!(text.contains(decompose));
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

const SMALL: &[&str] = &[
    "--phantom",
    "40 40 32",
    "--dim",
    "32 36",
    "--gantry-angle",
    "30",
];

fn args<'a>(graph: &'a str, out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec!["render", graph, "-o", out];
    v.extend_from_slice(SMALL);
    v.extend_from_slice(extra);
    v
}

fn compare(a: &[f32], b: &[f32], bricks: usize, exact: bool, what: &str) -> f32 {
    assert_eq!(a.len(), b.len(), "{what}: sizes");
    let max = b.iter().copied().fold(0f32, f32::max);
    assert!(max > 0.1, "{what}: empty image");
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    if exact {
        assert!(a == b, "{what}: differs by {diff} (expected equal bits)");
    } else {
        let tol = 4.0 * bricks as f32 * f32::EPSILON * max;
        assert!(diff <= tol, "{what}: differs by {diff} > {tol}");
    }
    diff / max
}

fn check(o: &Out, what: &str) {
    assert!(
        o.ok,
        "{what} failed ({:?}):\n{}\n{}",
        o.code, o.stdout, o.stderr
    );
}

#[test]
fn every_policy_on_two_and_three_ranks_renders_the_single_process_batch() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let limit = Duration::from_secs(240);
    for policy in ["Equal", "LoadBalanced", "MemoryBalanced", "Auto", "Dynamic"] {
        let g = graph(
            d,
            &format!("{policy}.ron"),
            &format!("bricks_per_device: 1, policy: {policy}"),
        );
        for np in [2, 3] {
            let (s, m) = (
                format!("s-{policy}-{np}.npy"),
                format!("m-{policy}-{np}.npy"),
            );
            // A batch of two views (one .npy of shape (2, rows, cols)).
            let o = run(single(np, &args(&g, &s, &["--num-angles", "2"])), d, limit);
            check(&o, &format!("{policy}: one process with {np} devices"));
            let o = run(
                mpirun(np, &[], &args(&g, &m, &["--num-angles", "2"])),
                d,
                limit,
            );
            check(&o, &format!("{policy}: mpirun -np {np}"));
            assert!(
                o.stdout
                    .contains(&format!("on {np} MPI ranks ({np} devices), {np} bricks")),
                "{}",
                o.stdout
            );
            let exact = matches!(policy, "Equal" | "MemoryBalanced");
            let rel = compare(
                &read_npy(&d.join(&m)),
                &read_npy(&d.join(&s)),
                np,
                exact,
                &format!("{policy} -np {np}"),
            );
            eprintln!("{policy} -np {np}: max difference {rel:.1e} of the maximum");
        }
    }
}

#[test]
fn ranks_of_cpus_alone_take_the_exact_default_as_one_process_does() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let limit = Duration::from_secs(120);
    // No graph and no --algorithm: the built-in graph, whose model the devices decide.
    let plain = |out: &'static str| {
        let mut v = vec!["render", "-o", out];
        v.extend_from_slice(SMALL);
        v
    };
    let o = run(single(2, &plain("s.npy")), d, limit);
    check(&o, "one process");
    assert!(o.stdout.contains("ray model exact"), "{}", o.stdout);
    let o = run(mpirun(2, &[], &plain("m.npy")), d, limit);
    check(&o, "mpirun -np 2");
    assert!(o.stdout.contains("drr: ray model exact"), "{}", o.stdout);
    // Both store int16 bricks, each scaled to its own largest value, and the calibrated cuts
    // differ from run to run: within the quantisation (1e-4 of the peak), far below trilinear's
    // departure from exact (1e-2).
    let (m, s) = (read_npy(&d.join("m.npy")), read_npy(&d.join("s.npy")));
    let max = s.iter().copied().fold(0f32, f32::max);
    let diff = m
        .iter()
        .zip(&s)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        max > 0.1 && diff <= 1e-4 * max,
        "differs by {diff} of {max}"
    );
}

#[test]
fn both_compositing_schemes_and_the_global_filter_agree_with_one_process() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let limit = Duration::from_secs(120);
    let g = graph(d, "equal.ron", "bricks_per_device: 1, policy: Equal");
    // --exponential: rank 0 applies Beer-Lambert to the sum.
    let o = run(single(3, &args(&g, "s.npy", &["-e"])), d, limit);
    check(&o, "one process");
    let base = read_npy(&d.join("s.npy"));
    for scheme in ["gather", "direct-send"] {
        let out = format!("{scheme}.npy");
        let o = run(
            mpirun(3, &[], &args(&g, &out, &["-e", "--compositing", scheme])),
            d,
            limit,
        );
        check(&o, scheme);
        let name = if scheme == "gather" {
            "(Gather)"
        } else {
            "(DirectSend)"
        };
        assert!(
            o.stdout.contains(&format!("drr: compositing {name}")),
            "{}",
            o.stdout
        );
        compare(&read_npy(&d.join(&out)), &base, 3, true, scheme);
    }
}

#[test]
fn rank_traces_merge_into_one_perfetto_file() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let g = graph(d, "equal.ron", "bricks_per_device: 1, policy: Equal");
    let o = run(
        mpirun(
            2,
            &[],
            &args(&g, "t.npy", &["--trace", "trace.json", "--profile"]),
        ),
        d,
        Duration::from_secs(120),
    );
    check(&o, "trace");
    assert!(o.stdout.contains("drr: trace of 2 ranks"), "{}", o.stdout);
    assert!(
        o.stdout.contains("rank 0:") && o.stdout.contains("rank 1:"),
        "profiles of both ranks: {}",
        o.stdout
    );
    let t: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("trace.json")).unwrap()).unwrap();
    let events = t["traceEvents"].as_array().unwrap();
    for rank in [0, 1] {
        let named = events.iter().any(|e| {
            e["name"] == "process_name"
                && e["args"]["name"]
                    .as_str()
                    .unwrap()
                    .starts_with(&format!("rank {rank} ("))
        });
        assert!(named, "no process group for rank {rank}");
        let spans = events
            .iter()
            .filter(|e| e["cat"] == "mpi" && e["args"]["rank"] == rank)
            .count();
        assert!(spans >= 8, "rank {rank}: {spans} compositing spans");
        let kernels = events
            .iter()
            .filter(|e| e["cat"] == "kernel" && e["pid"].as_u64().unwrap() / 1000 == rank + 1);
        assert!(kernels.count() > 0, "rank {rank}: no kernels");
    }
}

#[test]
fn each_rank_reads_only_its_slices_of_a_raw_volume() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let vol = drr::phantom::thorax_in([40, 36, 48], [200.0, 180.0, 240.0]);
    let ct: PathBuf = d.join("ct.mha");
    drr::io::metaimage::write(&ct, &vol, false).unwrap();
    let g = graph(d, "z.ron", "bricks_per_device: 1, policy: Equal, axis: Z");
    let ct = ct.display().to_string();
    let a = ["render", &g, "-I", &ct, "--dim", "32 36"];
    let o = run(
        single(2, &[&a[..], &["-o", "s.npy"]].concat()),
        d,
        Duration::from_secs(120),
    );
    check(&o, "one process");
    let o = run(
        mpirun(2, &[], &[&a[..], &["-o", "m.npy"]].concat()),
        d,
        Duration::from_secs(120),
    );
    check(&o, "mpirun");
    // Half the slices each, and the halo.
    for rank in [0, 1] {
        let want = format!("rank {rank} (");
        let line = o
            .stdout
            .lines()
            .find(|l| l.starts_with("drr: mpi:"))
            .unwrap_or("");
        let part = line
            .split("; ")
            .find(|p| p.contains(&want))
            .unwrap_or_else(|| panic!("{}", o.stdout));
        let pct: f64 = part
            .split("read ")
            .nth(1)
            .and_then(|s| s.split('%').next())
            .and_then(|s| s.parse().ok())
            .unwrap_or(100.0);
        assert!(pct < 60.0, "rank {rank} read {pct}%: {line}");
    }
    compare(
        &read_npy(&d.join("m.npy")),
        &read_npy(&d.join("s.npy")),
        2,
        true,
        "partial reads",
    );
}

#[test]
fn a_failing_rank_is_reported_by_the_others() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let g = graph(d, "equal.ron", "bricks_per_device: 1, policy: Equal");
    let env = [("DRR_MPI_FAULT", "rank=1,frame=1,kind=fail")];
    let o = run(
        mpirun(3, &env, &args(&g, "f.npy", &[])),
        d,
        Duration::from_secs(120),
    );
    assert!(!o.ok, "the job must fail");
    for rank in [0, 2] {
        let want = format!("error: drr rank {rank} of 3: rank 1 (");
        assert!(
            o.stderr.contains(&want) && o.stderr.contains("failed: fault injected at frame 1"),
            "{}",
            o.stderr
        );
    }
    assert!(!d.join("f.npy").exists(), "no output after a failure");
}

#[test]
fn a_hung_rank_is_named_and_the_job_ends() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let g = graph(d, "equal.ron", "bricks_per_device: 1, policy: Equal");
    let env = [("DRR_MPI_FAULT", "rank=1,frame=1,kind=hang")];
    let o = run(
        mpirun(3, &env, &args(&g, "h.npy", &["--mpi-timeout", "3"])),
        d,
        Duration::from_secs(120),
    );
    assert!(!o.ok, "the job must fail");
    assert!(
        o.stderr.contains(
            "error: drr rank 0 of 3: rank 1 did not answer within 3 s while compositing frame 1"
        ),
        "{}",
        o.stderr
    );
    assert!(o.took < Duration::from_secs(60), "took {:?}", o.took);
}

#[test]
fn a_rank_that_exits_ends_the_job() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let g = graph(d, "equal.ron", "bricks_per_device: 1, policy: Equal");
    let env = [("DRR_MPI_FAULT", "rank=1,frame=1,kind=exit")];
    let o = run(
        mpirun(2, &env, &args(&g, "x.npy", &[])),
        d,
        Duration::from_secs(120),
    );
    // mpirun sees the rank go and ends the job, naming it.
    assert!(!o.ok, "the job must fail");
    assert!(o.took < Duration::from_secs(60), "took {:?}", o.took);
    assert!(!d.join("x.npy").exists());
}

#[test]
fn bench_throughput_spans_both_ranks() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let a = [
        "bench",
        "--quick",
        "--only",
        "throughput",
        "--sizes",
        "64^3",
        "--angles",
        "3",
        "--json",
        "b.json",
    ];
    let o = run(mpirun(2, &[], &a), d, Duration::from_secs(60));
    check(&o, "mpirun drr bench");
    assert!(o.stdout.contains("compositing (Gather)"), "{}", o.stdout);
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("b.json")).unwrap()).unwrap();
    let rows = r["throughput"].as_array().unwrap();
    let policies: Vec<&str> = rows
        .iter()
        .map(|row| row["policy"].as_str().unwrap())
        .collect();
    assert_eq!(
        policies,
        ["LoadBalanced", "MemoryBalanced", "Dynamic"],
        "{}",
        o.stdout
    );
    for row in rows {
        let ranks: Vec<u64> = row["mpi"]["device_ranks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p[1].as_u64().unwrap())
            .collect();
        assert_eq!(ranks, [0, 1], "one device on each rank: {row}");
        assert_eq!(row["devices"], "cpu0+cpu1", "{row}");
        let fps = row["fps"]["median"].as_f64().unwrap();
        assert!(fps.is_finite() && fps > 0.0, "fps {fps}: {row}");
        assert!(
            row["mpi"]["composite_ms"]["median"].as_f64().unwrap() >= 0.0,
            "{row}"
        );
    }
    assert!(o.took < Duration::from_secs(30), "took {:?}", o.took);
}

#[test]
fn bench_under_mpirun_skips_the_single_process_sections() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let o = run(
        mpirun(2, &[], &["bench", "--only", "accuracy,peer"]),
        dir.path(),
        Duration::from_secs(60),
    );
    check(&o, "mpirun drr bench --only accuracy,peer");
    for s in ["accuracy", "peer"] {
        assert!(
            o.stdout
                .contains(&format!("note: {s}: skipped under mpirun")),
            "{}",
            o.stdout
        );
    }
    assert!(!o.stdout.contains("1. Throughput"), "{}", o.stdout);
}
