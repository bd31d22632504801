//! The `drr` command line end to end: outputs, batches, sidecars, files in, and bad input (a
//! clear message naming the flag or file, exit code 2, no output file).

use crate::common::binary::{assert_success, drr};

fn small() -> Vec<&'static str> {
    vec![
        "--phantom",
        "24 24 16",
        "--dim",
        "20 24",
        "--detector-size",
        "300 360",
    ]
}

fn graph() -> String {
    format!("{}/graphs/default.ron", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn renders_a_png_and_reports_what_it_did() {
    let dir = tempfile::tempdir().unwrap();
    let g = graph();
    let mut args = vec!["render", g.as_str(), "-o", "a.png", "--gantry-angle", "90"];
    args.extend(small());
    let out = drr(dir.path(), &args);
    assert_success(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("1 view of 20x24") && stdout.contains("window"),
        "{stdout}"
    );
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(dir.path().join("a.png")).unwrap(),
    ));
    let info = decoder.read_info().unwrap().info().clone();
    assert_eq!(
        (info.width, info.height, info.bit_depth),
        (24, 20, png::BitDepth::Sixteen)
    );
}

#[test]
fn batches_get_indexed_names_and_sidecars() {
    let dir = tempfile::tempdir().unwrap();
    let g = graph();
    let mut args = vec![
        "render",
        g.as_str(),
        "-o",
        "s.tif",
        "--num-angles",
        "3",
        "--geometry-sidecar",
    ];
    args.extend(small());
    let out = drr(dir.path(), &args);
    assert_success(&out);
    for i in 0..3 {
        assert!(dir.path().join(format!("s{i:04}.tif")).exists());
        let json: serde_json::Value = serde_json::from_slice(
            &std::fs::read(dir.path().join(format!("s{i:04}.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(json["rows"], 20);
        assert!(json["projection_matrix"]["rows"].as_array().unwrap().len() == 3);
    }
    // One stacked array for .npy.
    let mut args = vec!["render", g.as_str(), "-o", "s.npy", "--num-angles", "3"];
    args.extend(small());
    assert!(drr(dir.path(), &args).status.success());
    let npy = std::fs::read(dir.path().join("s.npy")).unwrap();
    assert!(String::from_utf8_lossy(&npy[..128]).contains("'shape': (3, 20, 24)"));
}

#[test]
fn reads_a_volume_file_with_physics_options() {
    let dir = tempfile::tempdir().unwrap();
    let v = drr::Volume::new(
        [12, 10, 8],
        [2.0; 3],
        [-11.0, -9.0, -7.0],
        drr::Volume::identity_direction(),
        drr::Units::MuPerMm,
        vec![0.02; 960],
    )
    .unwrap();
    drr::io::metaimage::write(&dir.path().join("v.mha"), &v, true).unwrap();
    let g = graph();
    let args = [
        "render",
        g.as_str(),
        "-I",
        "v.mha",
        "--hu-conversion",
        "none",
        "--algorithm",
        "exact",
        "--dim",
        "8 8",
        "--detector-size",
        "60 60",
        "-o",
        "v.pfm",
    ];
    let out = drr(dir.path(), &args);
    assert_success(&out);
    assert!(String::from_utf8_lossy(&out.stdout).contains("12x10x8 volume"));
    assert!(dir.path().join("v.pfm").exists());
}

#[test]
fn bad_input_names_the_problem_exits_2_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("bad.ron"),
        "(version: 1, nodes: { \"m\": RayMrch() }, edges: [])",
    )
    .unwrap();
    let g = graph();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--dim", "512"], "--dim"),
        (vec!["--dim", "0 5"], "--dim"),
        (vec!["--sad", "nan"], "--sad"),
        (vec!["--sad", "-5"], "--sad"),
        (vec!["--step", "0"], "--step"),
        (vec!["--num-angles", "0"], "--num-angles"),
        (vec!["--isocenter", "1 2"], "--isocenter"),
        (vec!["--detector-size", "300 inf"], "--detector-size"),
        (vec!["--vup", "1 0 0", "--nrm", "2 0 0"], "--vup"),
        (vec!["-I", "missing.nii"], "missing.nii"),
        (vec!["--mask", "m.nii"], "--labels"),
        (
            vec!["--hu-conversion", "none", "--mu-water", "0.02"],
            "--mu-water",
        ),
    ];
    for (extra, needle) in cases {
        let mut args = vec!["render", g.as_str(), "-o", "never.png"];
        args.extend(extra.iter().copied());
        let out = drr(dir.path(), &args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra:?}: {err}");
        assert!(
            err.contains(needle),
            "{extra:?}: the message must name {needle}: {err}"
        );
        assert!(!err.contains("panicked"), "{extra:?}: {err}");
    }
    let out = drr(
        dir.path(),
        &["render", "bad.ron", "-o", "never.png", "--phantom", "8 8 8"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        err.contains("bad.ron:1:") && err.contains("did you mean `RayMarch`"),
        "{err}"
    );
    // No output, and no temporary file left behind.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        left,
        vec![std::ffi::OsString::from("bad.ron")],
        "files left: {left:?}"
    );
}

#[test]
fn a_scene_file_gives_volume_views_and_pose() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("s.ron"),
        r#"(
            version: 1,
            volume: Phantom(dims: (20, 20, 12)),
            pose: (rotation_deg: (0, 0, 10), translation_mm: (2, 0, 0)),
            views: [
                ConeBeam(gantry_angle_deg: 90, dim: (16, 20), detector_size_mm: (300, 360)),
                Matrix(p: ((0.5, 0, 0, 10), (0, 0, -0.5, 8), (0, 0.001, 0, 1)), dim: (16, 20), sid_mm: 1500),
            ],
        )"#,
    )
    .unwrap();
    let g = graph();
    let out = drr(
        dir.path(),
        &["render", g.as_str(), "--scene", "s.ron", "-o", "v.png"],
    );
    assert_success(&out);
    assert!(dir.path().join("v0000.png").exists() && dir.path().join("v0001.png").exists());
    // Geometry flags and a scene conflict.
    let out = drr(
        dir.path(),
        &["render", g.as_str(), "--scene", "s.ron", "--sad", "900"],
    );
    assert_eq!(out.status.code(), Some(2));
    // Scene mistakes point at line and column.
    std::fs::write(
        dir.path().join("t.ron"),
        "(\n version: 1,\n volume: Phantom(dims: (8, 8, 8)),\n views: [ConeBeam(sad: 5)],\n)",
    )
    .unwrap();
    let out = drr(dir.path(), &["render", g.as_str(), "--scene", "t.ron"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(err.contains("t.ron:4:") && err.contains("sad_mm"), "{err}");
}
