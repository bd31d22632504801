//! `drr register` end to end: targets rendered by `drr render` with the exact (Siddon) march at a
//! known pose, registered with the trilinear march from the identity (so the optimizer never
//! sees its own image), the pose recovered within tolerance; every bad input exits 2 naming
//! its flag; a spent budget exits 3 with the result written.

use std::path::Path;

use crate::common::binary::{assert_success, drr};

const TRUTH: &str = "2 -1.5 3 4 -12 5";
const TRUTH_V: [f64; 6] = [2.0, -1.5, 3.0, 4.0, -12.0, 5.0];

/// AP (gantry 90) and lateral (0): 64 x 64 pixels over 450 mm at the detector.
const VIEWS: &[&str] = &[
    "--phantom",
    "64 64 48",
    "--dim",
    "64 64",
    "--detector-size",
    "450 450",
    "--gantry-angle",
    "90",
    "--num-angles",
    "2",
    "--gantry-angle-spacing",
    "-90",
];

/// Renders the two targets t0000.pfm (AP) and t0001.pfm (lateral) into `dir`.
fn targets(dir: &Path) {
    let mut args = vec!["render"];
    args.extend_from_slice(VIEWS);
    args.extend_from_slice(&["--algorithm", "exact", "--pose", TRUTH, "-o", "t.pfm"]);
    assert_success(&drr(dir, &args));
}

fn register(dir: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["register", "--target", "t0000.pfm", "--target", "t0001.pfm"];
    args.extend_from_slice(VIEWS);
    args.extend_from_slice(extra);
    drr(dir, &args)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn register_recovers_a_known_pose_from_two_views() {
    let dir = tempfile::tempdir().unwrap();
    targets(dir.path());
    let out = register(
        dir.path(),
        &["--true-pose", TRUTH, "-o", "r.json", "--overlay", "o.png"],
    );
    assert_success(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("pose \""), "{stdout}");
    let r = json(&dir.path().join("r.json"));
    assert_eq!(r["converged"], true, "{r}");
    let pose: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
    // Measured: within 0.1 degree and 0.07 mm; mTRE 0.21 mm (3D), 0.14 and 0.16 mm (projected).
    for k in 0..3 {
        assert!((pose[k] - TRUTH_V[k]).abs() < 0.5, "rotation {pose:?}");
        assert!(
            (pose[k + 3] - TRUTH_V[k + 3]).abs() < 1.0,
            "translation {pose:?}"
        );
    }
    let mtre_3d = r["mtre"]["mtre_3d_mm"].as_f64().unwrap();
    assert!(mtre_3d < 1.0, "{mtre_3d}");
    for p in r["mtre"]["mtre_projected_mm"].as_array().unwrap() {
        assert!(p.as_f64().unwrap() < 1.0, "{p}");
    }
    assert!(r["metric"].as_f64().unwrap() > r["initial_metric"].as_f64().unwrap());
    assert!(r["evaluations"].as_u64().unwrap() > 10);
    assert!(r["iterations"].as_u64().unwrap() > 0);
    assert!(r["seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(r["metric_name"], "mncc");
    // One overlay per target, the target's size.
    for name in ["o0000.png", "o0001.png"] {
        let file = std::fs::File::open(dir.path().join(name)).unwrap();
        let reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .unwrap();
        let info = reader.info();
        assert_eq!((info.width, info.height), (64, 64), "{name}");
        assert_eq!(info.color_type, png::ColorType::Rgb, "{name}");
    }
}

#[test]
fn a_spent_budget_exits_3_and_says_so_in_the_result() {
    let dir = tempfile::tempdir().unwrap();
    targets(dir.path());
    let out = register(
        dir.path(),
        &[
            "--stages",
            "nelder-mead@2",
            "--max-evaluations",
            "15",
            "-o",
            "r.json",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{stderr}");
    assert!(stderr.contains("did not converge"), "{stderr}");
    let r = json(&dir.path().join("r.json"));
    assert_eq!(r["converged"], false);
    assert!(r["stop"].as_str().unwrap().contains("budget"), "{r}");
}

/// Writes a 64 x 64 PFM of `value` (a NaN at one pixel when `nan`).
fn pfm(path: &Path, value: f32, nan: bool) {
    let mut bytes = b"Pf\n64 64\n-1.0\n".to_vec();
    for i in 0..64 * 64 {
        let v = if nan && i == 64 * 30 + 17 {
            f32::NAN
        } else {
            value
        };
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn bad_registration_input_exits_2_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    targets(dir.path());
    pfm(&dir.path().join("flat.pfm"), 1.5, false);
    pfm(&dir.path().join("nan.pfm"), 1.5, true);
    write_pfm(&dir.path().join("small.pfm"), 8, &[1.0; 64]);
    let two = ["--target", "t0000.pfm", "--target", "t0001.pfm"];
    let ap = [
        "--target",
        "t0000.pfm",
        "--phantom",
        "64 64 48",
        "--dim",
        "64 64",
    ];
    let cases: Vec<(&str, Vec<&str>, &str)> = vec![
        (
            "the detector is not the target's size",
            [
                &two[..],
                &[
                    "--phantom",
                    "64 64 48",
                    "--dim",
                    "32 32",
                    "--num-angles",
                    "2",
                ],
            ]
            .concat(),
            "is 64x64 pixels but its projection's detector is 32x32",
        ),
        (
            "two targets, one view",
            [&two[..], &["--phantom", "64 64 48", "--dim", "64 64"]].concat(),
            "2 target(s) but the geometry gives 1 view(s)",
        ),
        (
            "a constant target",
            vec![
                "--target",
                "flat.pfm",
                "--phantom",
                "64 64 48",
                "--dim",
                "64 64",
            ],
            "is constant",
        ),
        (
            "a NaN in the target",
            vec![
                "--target",
                "nan.pfm",
                "--phantom",
                "64 64 48",
                "--dim",
                "64 64",
            ],
            "pixel (33, 17) is NaN (not finite)",
        ),
        (
            "no overlap at the initial pose",
            [
                &two[..],
                &VIEWS[2..],
                &["--phantom", "64 64 48", "--init-pose", "0 0 0 0 0 3000"],
            ]
            .concat(),
            "--init-pose: the DRR for --target t0000.pfm is empty where the target is",
        ),
        (
            "a missing target file",
            vec![
                "--target",
                "nope.png",
                "--phantom",
                "64 64 48",
                "--dim",
                "64 64",
            ],
            "nope.png",
        ),
        (
            "--pose instead of --init-pose",
            vec!["--target", "t0000.pfm", "--dim", "64 64", "--pose", TRUTH],
            "--pose: drr register starts from --init-pose",
        ),
        (
            "an unknown optimizer",
            vec!["--target", "t0000.pfm", "--stages", "powell"],
            "`powell` is no optimizer",
        ),
        (
            "an overlay that is not a PNG",
            vec!["--target", "t0000.pfm", "--overlay", "o.tif"],
            "--overlay o.tif: the overlay is a PNG",
        ),
        (
            "a pyramid of another length than the stages",
            vec!["--target", "t0000.pfm", "--pyramid", "2"],
            "--pyramid: 1 factor(s) for 2 stage(s) of --stages",
        ),
        (
            "a pyramid factor out of range",
            vec!["--target", "t0000.pfm", "--pyramid", "2,0"],
            "`0`: a volume factor is 1 to 16",
        ),
        (
            "one mask for two targets",
            [&two[..], VIEWS, &["--target-mask", "flat.pfm"]].concat(),
            "--target-mask: 1 mask(s) for 2 target(s)",
        ),
        (
            "a mask of another size than its target",
            [&ap[..], &["--target-mask", "small.pfm"]].concat(),
            "--target-mask small.pfm: 8x8 pixels, its target t0000.pfm is 64x64",
        ),
        (
            "a border that leaves nothing",
            [&ap[..], &["--mask-border", "32"]].concat(),
            "--mask-border 32: leaves no pixel of the 64x64 target t0000.pfm",
        ),
    ];
    for (what, extra, message) in cases {
        let mut args = vec!["register"];
        args.extend_from_slice(&extra);
        let out = drr(dir.path(), &args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {stderr}");
        assert!(stderr.contains(message), "{what}: {stderr}");
        assert!(!stderr.contains("panicked"), "{what}: {stderr}");
    }
}

/// Writes a `side` x `side` PFM of `values` (in the file's order).
fn write_pfm(path: &Path, side: usize, values: &[f32]) {
    let mut bytes = format!("Pf\n{side} {side}\n-1.0\n").into_bytes();
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}

/// A 64 x 64 PFM's values (after its 3-line header).
fn read_pfm(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    let header = b"Pf\n64 64\n-1.0\n".len();
    bytes[header..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Whether the file's pixel `i` lies in the "burnt-in text" box or the 3-pixel border.
fn in_box(i: usize) -> bool {
    let (r, c) = (i / 64, i % 64);
    (5..15).contains(&r) && (8..40).contains(&c)
}
fn on_border(i: usize) -> bool {
    let (r, c) = (i / 64, i % 64);
    r < 3 || c < 3 || r >= 61 || c >= 61
}

/// The pose a short, deterministic search ends at (a spent budget exits 3 with the result).
fn short_search(dir: &Path, target: &str, extra: &[&str]) -> Vec<f64> {
    let mut args = vec!["register", "--target", target];
    args.extend_from_slice(&VIEWS[..8]);
    args.extend_from_slice(&[
        "--stages",
        "nelder-mead@2",
        "--max-evaluations",
        "40",
        "-o",
        "short.json",
    ]);
    args.extend_from_slice(extra);
    let out = drr(dir, &args);
    let code = out.status.code();
    assert!(
        code == Some(0) || code == Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_value(json(&dir.join("short.json"))["pose"].clone()).unwrap()
}

#[test]
fn masked_pixels_change_no_metric_and_the_border_is_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    targets(d);
    // The AP target with burnt-in text (a bright box) and a hot border, and a mask of the box.
    let clean = read_pfm(&d.join("t0000.pfm"));
    let max = clean.iter().copied().fold(0f32, f32::max);
    let marked: Vec<f32> = (0..64 * 64)
        .map(|i| {
            if in_box(i) || on_border(i) {
                3.0 * max
            } else {
                clean[i]
            }
        })
        .collect();
    write_pfm(&d.join("marked.pfm"), 64, &marked);
    let mask: Vec<f32> = (0..64 * 64)
        .map(|i| if in_box(i) { 0.0 } else { 1.0 })
        .collect();
    write_pfm(&d.join("mask.pfm"), 64, &mask);
    for metric in ["ncc", "gradncc", "mncc", "mi", "nmi"] {
        let with = |target| {
            short_search(
                d,
                target,
                &[
                    "--metric",
                    metric,
                    "--target-mask",
                    "mask.pfm",
                    "--mask-border",
                    "3",
                ],
            )
        };
        // The masked pixels take no part: the search is the same step for step.
        assert_eq!(with("t0000.pfm"), with("marked.pfm"), "{metric}");
    }
    // Without the mask the marks move the search (the comparison above could fail).
    let plain = short_search(d, "t0000.pfm", &["--metric", "ncc"]);
    let marked = short_search(d, "marked.pfm", &["--metric", "ncc"]);
    assert_ne!(plain, marked);
}

#[test]
fn a_volume_pyramid_registers_two_views() {
    let dir = tempfile::tempdir().unwrap();
    targets(dir.path());
    let out = register(
        dir.path(),
        &["--pyramid", "2,1", "--true-pose", TRUTH, "-o", "r.json"],
    );
    assert_success(&out);
    let r = json(&dir.path().join("r.json"));
    let levels: Vec<u64> = r["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["level"].as_u64().unwrap())
        .collect();
    // CMA-ES on the volume halved (renderer 1), Nelder-Mead on the full one (renderer 0).
    assert_eq!(levels, vec![1, 0]);
    let mtre_3d = r["mtre"]["mtre_3d_mm"].as_f64().unwrap();
    assert!(mtre_3d < 1.0, "{mtre_3d}");
}
