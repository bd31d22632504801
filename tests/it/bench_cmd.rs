//! `drr bench` end to end on a tiny scene (what it reports, not how fast), and `drr render`
//! with no graph argument from a directory that has no graphs/ (the default graph is built in).

use crate::common::binary::{assert_success, drr};

#[test]
fn bench_reports_every_row_it_ran_and_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "bench",
        "--quick",
        "--only",
        "throughput,loop",
        "--sizes",
        "24x20x16",
        "--angles",
        "3",
        "--poses",
        "4",
    ];
    let out = drr(dir.path(), &[&args[..], &["--json", "b.json"]].concat());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("1. Throughput") && stdout.contains("3. Embedded loop"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("b.json")).unwrap()).unwrap();
    let rows = json["throughput"].as_array().unwrap();
    assert!(!rows.is_empty(), "a throughput row per device set");
    for row in rows {
        assert_eq!(row["size"], serde_json::json!([24, 20, 16]));
        assert_eq!(row["views"], 3, "{row}");
        let fps = &row["fps"];
        let (lo, med, hi) = (
            fps["min"].as_f64().unwrap(),
            fps["median"].as_f64().unwrap(),
            fps["max"].as_f64().unwrap(),
        );
        assert!(lo > 0.0 && lo <= med && med <= hi, "{fps}");
        assert!(
            row["memory_bytes"]
                .as_array()
                .unwrap()
                .iter()
                .all(|m| m[1].as_u64().unwrap() > 0),
            "{row}"
        );
        let share: f64 = row["device_share"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d[1].as_f64().unwrap())
            .sum();
        assert!((share - 1.0).abs() < 1e-9, "device shares sum to 1: {row}");
    }
    let lp = &json["embedded"];
    assert_eq!(lp["poses"], 4);
    let ncc = lp["ncc_best"].as_f64().unwrap();
    assert!(
        ncc > 0.5 && ncc <= 1.0 + 1e-12,
        "poses near the target correlate with it: {lp}"
    );
    // Sections that did not run leave their lists empty rather than invented.
    assert!(
        json["accuracy"].as_array().unwrap().is_empty()
            && json["peer"].as_array().unwrap().is_empty()
    );
}

#[test]
fn bench_refuses_bad_sizes_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    for bad in ["0x4x4", "512", "12^", "axbxc"] {
        let out = drr(dir.path(), &["bench", "--sizes", bad, "--json", "b.json"]);
        assert_eq!(out.status.code(), Some(2), "--sizes {bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--sizes"), "{err}");
        assert!(!dir.path().join("b.json").exists());
    }
}

#[test]
fn render_needs_no_graph_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = drr(
        dir.path(),
        &[
            "render",
            "-o",
            "d.png",
            "--phantom",
            "24 24 16",
            "--dim",
            "16 16",
        ],
    );
    assert_success(&out);
    assert!(dir.path().join("d.png").exists());
}

#[test]
fn bench_creates_its_trace_dir_and_splits_bricks_per_device() {
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "bench",
        "--quick",
        "--only",
        "throughput",
        "--sizes",
        "24x20x16",
        "--angles",
        "2",
        "--bricks-per-device",
        "2",
        "--trace-dir",
        "traces/new",
        "--json",
        "b.json",
    ];
    let out = drr(dir.path(), &args);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("2 per device"), "{stdout}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("b.json")).unwrap()).unwrap();
    for row in json["throughput"].as_array().unwrap() {
        let devices = row["devices"].as_str().unwrap().split('+').count();
        assert_eq!(row["bricks"], 2 * devices, "{row}");
    }
    let traces: Vec<_> = std::fs::read_dir(dir.path().join("traces/new"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert!(!traces.is_empty(), "one trace per device set");
    for t in &traces {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(t).unwrap()).unwrap();
        assert!(
            v["traceEvents"].as_array().is_some_and(|e| !e.is_empty()),
            "{t:?}"
        );
    }
    // A trace dir that cannot be made fails before anything runs, naming the flag.
    std::fs::write(dir.path().join("file"), b"x").unwrap();
    let out = drr(
        dir.path(),
        &[
            "bench",
            "--quick",
            "--only",
            "throughput",
            "--trace-dir",
            "file/sub",
            "--json",
            "c.json",
        ],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--trace-dir"), "{err}");
    assert!(!String::from_utf8_lossy(&out.stdout).contains("1. Throughput"));
    assert!(!dir.path().join("c.json").exists());
}
