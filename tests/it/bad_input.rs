//! Bad input, item by item (issue 6): RON graphs report every problem at once with
//! file:line:col and the valid alternatives; every numeric `drr render` flag refuses
//! malformed, zero, negative, non-finite and wrong-count values with a message naming the flag
//! and exit code 2; volume headers that claim more than their file holds are refused before
//! anything is allocated for them; and no output file is ever left in part.
//!
//! Readers' field-by-field errors are in tests/it/io_metaimage_nrrd.rs and
//! tests/it/io_nifti_dicom.rs; inputs fuzzing found are replayed by tests/fuzz_inputs.rs.

use std::path::Path;

use dicom_core::VR;
use dicom_core::value::PrimitiveValue;
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use drr::engine::Problem;
use drr::io::{Quiet, read_volume};

use crate::common::binary::{assert_success, drr, files_in};
use crate::common::compress::{gzip, zlib};
use crate::common::dicom::{self, put};
use crate::common::nifti::Nii;
// The largest single allocation each test thread makes, so a test can show that a header's
// claim was refused before memory was sized by it.
use crate::common::peak::peak_of;

// ---------------------------------------------------------------------------------------------
// RON graphs

/// The problems of an invalid graph, and the whole message as the CLI prints it.
#[track_caller]
fn problems(text: &str) -> (Vec<Problem>, String) {
    match drr::parse_graph("bad.ron", text) {
        Ok(_) => panic!("expected an invalid graph:\n{text}"),
        Err(drr::DrrError::Graph(e)) => (e.problems().to_vec(), e.to_string()),
        Err(e) => panic!("not a graph error: {e}"),
    }
}

/// The one problem whose message contains `needle`: it has a position, and the full message
/// prints it as `bad.ron:line:col: `.
#[track_caller]
fn find<'a>(all: &'a [Problem], message: &str, needle: &str) -> &'a Problem {
    let found: Vec<&Problem> = all.iter().filter(|p| p.message.contains(needle)).collect();
    assert_eq!(
        found.len(),
        1,
        "expected one problem with {needle:?} in:\n{message}"
    );
    let p = found[0];
    let pos = p
        .pos
        .unwrap_or_else(|| panic!("no line:col for {needle:?}:\n{message}"));
    assert!(
        message.contains(&format!("bad.ron:{pos}: {}", p.message)),
        "{message}"
    );
    p
}

#[track_caller]
fn at(p: &Problem, line: usize, col: usize) {
    let pos = p.pos.unwrap();
    assert_eq!((pos.line, pos.col), (line, col), "{}", p.message);
}

#[test]
fn graph_syntax_errors_give_line_and_column() {
    let (all, message) =
        problems("(\n    version: 1,\n    nodes: { \"m\": RayMarch( },\n    edges: [],\n)");
    assert_eq!(all.len(), 1, "{message}");
    assert!(message.starts_with("bad.ron:3:"), "{message}");
    let (all, message) = problems("(version: 1, nodes: {}, edges: [(\"a\", \"b\"]");
    assert_eq!(all.len(), 1);
    assert!(message.starts_with("bad.ron:1:"), "{message}");
    // Text that is no RON at all, and an empty file.
    let (_, message) = problems("this is not a graph");
    assert!(message.starts_with("bad.ron:1:"), "{message}");
    let (_, message) = problems("");
    assert!(message.starts_with("bad.ron:1:"), "{message}");
}

#[test]
fn graph_schema_errors_list_the_valid_alternatives_and_suggest_one() {
    let cases = [
        // A node kind.
        (
            "\"m\": RayMrch()",
            "RayMrch",
            &["`Decompose`", "`RayMarch`", "`GlobalFilter`"][..],
            "`RayMarch`",
        ),
        // A node's field.
        (
            "\"m\": RayMarch(step_voxel: 0.5)",
            "step_voxel",
            &["`step_voxels`", "`model`"],
            "`step_voxels`",
        ),
        // A parameter's value.
        (
            "\"m\": RayMarch(model: Trilinar)",
            "Trilinar",
            &["`Trilinear`", "`Nearest`"],
            "`Trilinear`",
        ),
        // A filter operation.
        (
            "\"f\": PreFilter(ops: [Gausian(sigma_voxels: 1)])",
            "Gausian",
            &["`Gaussian`", "`HuToMu`"],
            "`Gaussian`",
        ),
        // Where a node runs.
        (
            "\"s\": Composite(on: Hots)",
            "Hots",
            &["`Host`", "`Kind`"],
            "`Host`",
        ),
    ];
    for (node, found, expected, suggestion) in cases {
        let text = format!(
            "(\n    version: 1,\n    nodes: {{\n        {node},\n    }},\n    edges: [],\n)"
        );
        let (all, message) = problems(&text);
        assert_eq!(all.len(), 1, "{message}");
        assert!(message.starts_with("bad.ron:4:"), "{message}");
        assert!(all[0].message.contains(found), "{message}");
        for e in expected {
            assert!(all[0].message.contains(e), "{message} does not list {e}");
        }
        assert_eq!(
            all[0].help.as_deref(),
            Some(format!("did you mean {suggestion}?").as_str()),
            "{message}"
        );
    }
    // A top-level field.
    let (all, message) = problems("(\n    version: 1,\n    nodes: {},\n    edgs: [],\n)");
    assert!(
        message.starts_with("bad.ron:4:") && message.contains("`edges`"),
        "{message}"
    );
    assert_eq!(all[0].help.as_deref(), Some("did you mean `edges`?"));
}

#[test]
fn graph_versions_are_read_first() {
    // Unknown and malformed versions, before any other field is looked at.
    for (text, needle) in [
        (
            "(\n  version: 2,\n  nodes: { \"m\": NoSuchNode() },\n  edges: [],\n)",
            "unknown graph version 2",
        ),
        (
            "(\n  version: -1, nodes: {}, edges: [])",
            "unknown graph version -1",
        ),
        ("(\n  version: 1.5, nodes: {}, edges: [])", "not an integer"),
        (
            "(\n  version: \"1\", nodes: {}, edges: [])",
            "not an integer",
        ),
    ] {
        let (all, message) = problems(text);
        assert_eq!(all.len(), 1, "{message}");
        let p = find(&all, &message, needle);
        at(p, 2, 3);
        assert!(p.message.contains("this drr reads version 1"), "{message}");
    }
    let (all, message) = problems("(nodes: {}, edges: [])");
    at(find(&all, &message, "missing `version:`"), 1, 1);
}

/// One file with every semantic mistake: all are reported at once, each at its line:col, with
/// a suggestion where one is close.
const SEMANTIC: &str = r#"(
    version: 1,
    nodes: {
        "split": Decompose(bricks_per_device: 0),
        "march": RayMarch(model: Nearest, step_voxels: 0),
        "blur": PostFilter(ops: [Gaussian2D(sigma_px: -1)]),
        "sum": Composite(),
        "film": GlobalFilter(ops: [Window16(low: 1, high: 0)]),
        "a": PostFilter(ops: []),
        "b": PostFilter(ops: []),
    },
    edges: [
        ("split", "mrch"),
        ("march.tiles", "blur"),
        ("blur", "sum.tile"),
        ("split", "film"),
        ("a", "b"), ("b", "a"),
    ],
)"#;

#[test]
fn graph_semantic_problems_are_reported_together_with_suggestions() {
    let (all, message) = problems(SEMANTIC);
    // Out-of-range parameters, at the parameter.
    at(
        find(
            &all,
            &message,
            "split.bricks_per_device: 0 must be between 1 and 4096",
        ),
        4,
        28,
    );
    at(
        find(
            &all,
            &message,
            "march.step_voxels: 0 must be greater than 0",
        ),
        5,
        43,
    );
    at(
        find(&all, &message, "sigma_px: -1 must be greater than 0"),
        6,
        45,
    );
    at(
        find(
            &all,
            &message,
            "film.high: window high 0 must be above low 1",
        ),
        8,
        53,
    );
    // Unknown node and ports in edges, at the edge's end, with the node's ports listed.
    let p = find(&all, &message, "edge names unknown node `mrch`");
    at(p, 13, 19);
    assert_eq!(p.help.as_deref(), Some("did you mean `march`?"));
    let p = find(
        &all,
        &message,
        "march (RayMarch) has no output `tiles`; its outputs: march.tile",
    );
    at(p, 14, 10);
    assert_eq!(p.help.as_deref(), Some("did you mean `tile`?"));
    let p = find(
        &all,
        &message,
        "sum (Composite) has no input `tile`; its inputs: sum.tiles",
    );
    assert_eq!(p.help.as_deref(), Some("did you mean `tiles`?"));
    // Port kinds that do not match, naming both ends.
    at(
        find(
            &all,
            &message,
            "edge split.bricks -> film.image: split.bricks is a Brick but film.image takes a Image",
        ),
        16,
        10,
    );
    // The cycle, as a path.
    at(find(&all, &message, "cycle: a -> b -> a"), 9, 9);
    assert!(
        message.contains(&format!("{} problems in bad.ron", all.len())),
        "{message}"
    );
    assert!(all.len() >= 10, "{message}");
}

#[test]
fn graph_structure_problems_name_what_to_do() {
    // A per-brick node with no decomposition upstream.
    let (all, message) = problems(
        r#"(version: 1, nodes: {
            "march": RayMarch(),
            "sum": Composite(),
        }, edges: [("march", "sum")])"#,
    );
    let p = find(&all, &message, "input march.brick (Brick) is not connected");
    at(p, 2, 13);
    assert!(
        p.help
            .as_deref()
            .unwrap()
            .contains("downstream of the node that splits the volume"),
        "{message}"
    );
    // Two decompositions, a doubly fed input, a duplicate node, and two open outputs.
    let (all, message) = problems(
        r#"(version: 1, nodes: {
            "s1": Decompose(),
            "s2": Decompose(),
            "m1": RayMarch(),
            "sum": Composite(),
            "sum": Composite(),
        }, edges: [("s1", "m1"), ("s2", "m1")])"#,
    );
    find(
        &all,
        &message,
        "only one node may split the volume, found: s1, s2",
    );
    find(
        &all,
        &message,
        "input m1.brick is fed twice: by s1.bricks and by s2.bricks",
    );
    find(&all, &message, "node `sum` is declared twice");
    find(&all, &message, "output m1.tile (Tile) is not connected");
    // No nodes at all.
    let (all, message) = problems("(version: 1, nodes: {}, edges: [])");
    find(&all, &message, "the graph has no nodes");
}

#[test]
fn graph_parameter_ranges() {
    let node =
        |n: &str| format!("(\n  version: 1,\n  nodes: {{\n    \"n\": {n},\n  }},\n  edges: [],\n)");
    for (n, needle) in [
        (
            "RayMarch(step_voxels: -0.5)",
            "step_voxels: -0.5 must be greater than 0",
        ),
        (
            "RayMarch(step_voxels: NaN)",
            "step_voxels: NaN must be greater than 0",
        ),
        (
            "RayMarch(step_voxels: inf)",
            "step_voxels: inf must be greater than 0",
        ),
        (
            "RayMarch(step_voxels: 500)",
            "step_voxels: 500 voxels skips nearly everything",
        ),
        (
            "RayMarch(samples_per_lookup: 0)",
            "samples_per_lookup: 0 must be 1 to 64",
        ),
        (
            "RayMarch(segments: 3)",
            "segments: 3 must be 1, 2, 4, 8 or 16",
        ),
        (
            "Decompose(memory_fraction: 1.5)",
            "memory_fraction: 1.5 must be in (0, 1]",
        ),
        (
            "PreFilter(ops: [Downsample(factor: 0)])",
            "factor: 0 must be between 1 and",
        ),
        (
            "PreFilter(ops: [Gaussian(sigma_voxels: 0)])",
            "sigma_voxels: 0 must be greater than 0",
        ),
        (
            "PreFilter(ops: [HuToMu(mu_water_per_mm: -1)])",
            "mu_water_per_mm: -1 must be positive",
        ),
        (
            "GlobalFilter(ops: [Gamma(gamma: 0)])",
            "gamma: 0 must be greater than 0",
        ),
        (
            "GlobalFilter(ops: [WindowLevel(window: 0, level: 0)])",
            "window: 0 must be greater than 0",
        ),
    ] {
        let (all, message) = problems(&node(n));
        let p = find(&all, &message, needle);
        assert_eq!(p.pos.unwrap().line, 4, "{message}");
    }
}

#[test]
fn graph_placement_compute_queues_are_checked() {
    let text = |n: &str| {
        format!(
            "(\n  version: 1,\n  placement: (compute_queues: {n}),\n  nodes: {{ \"n\": RayMarch() }},\n  edges: [],\n)"
        )
    };
    let (all, message) = problems(&text("7"));
    let p = find(
        &all,
        &message,
        "placement.compute_queues: 7 is not a number of compute queues from 1 to 4",
    );
    at(p, 3, 15);
    let (all, message) = problems(&text("0"));
    find(&all, &message, "placement.compute_queues: 0 is not");
    // Not a count at all: ron's own message, with its position.
    let (all, message) = problems(&text("-1"));
    assert!(all.iter().all(|p| p.pos.is_some()), "{message}");
}

#[test]
fn validate_reports_every_problem_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.ron"), SEMANTIC).unwrap();
    let out = drr(dir.path(), &["validate", "bad.ron"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("bad.ron:13:19: edge names unknown node `mrch`")
            && err.contains("cycle: a -> b -> a"),
        "{err}"
    );
    let out = drr(dir.path(), &["validate", "missing.ron"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.ron"));
}

// ---------------------------------------------------------------------------------------------
// CLI values

#[test]
fn every_numeric_flag_refuses_bad_values_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    // (flag, bad values). Each value is passed as the flag's next argument, as a user types it.
    let cases: &[(&str, &[&str])] = &[
        ("--sad", &["abc", "0", "-5", "-0", "inf", "NaN", "1 2", ""]),
        ("--sid", &["x", "0", "-1500", "-inf", "1e999"]),
        (
            "--dim",
            &[
                "512",
                "1 2 3",
                "0 5",
                "5 0",
                "-5 5",
                "5.5 5",
                "a b",
                "1e3 5",
                "99999999999999999999 2",
                "",
            ],
        ),
        (
            "--detector-size",
            &["300", "0 300", "-300 300", "300 inf", "300 NaN", "x 300"],
        ),
        ("--image-center", &["1", "1 2 3", "nan 1", "1 inf", "a b"]),
        (
            "--isocenter",
            &["1 2", "1 2 3 4", "1 2 nan", "-inf 0 0", "x y z"],
        ),
        ("--nrm", &["1 0", "0 0 0", "1 nan 0", "a b c"]),
        ("--vup", &["0 1", "0 0 0", "0 0 inf", "-1 0 0 extra"]),
        ("--gantry-angle", &["ninety", "inf", "-inf", "NaN", "1 2"]),
        ("--gantry-angle-spacing", &["x", "inf", "NaN"]),
        (
            "--num-angles",
            &["0", "-1", "1.5", "x", "inf", "1000000", "1 2"],
        ),
        (
            "--pose",
            &["1 2 3", "1 2 3 4 5 6 7", "0 0 0 0 0 nan", "a 0 0 0 0 0"],
        ),
        (
            "--step",
            &["0", "-1", "-0.5", "inf", "NaN", "1e-50", "1e39", "200", "x"],
        ),
        ("--mu-water", &["0", "-0.02", "inf", "NaN", "x"]),
        (
            "--phantom",
            &[
                "8 8",
                "0 8 8",
                "-8 8 8",
                "8 8 x",
                "100000 100000 100000",
                "99999999999999999999 1 1",
            ],
        ),
        ("--devices", &["", " , "]),
    ];
    for (flag, values) in cases {
        for value in values.iter() {
            let mut args = vec!["render", "-o", "never.png", "--dim", "8 8", flag, value];
            if *flag == "--dim" {
                args.drain(3..5);
            }
            if *flag != "--phantom" {
                args.extend(["--phantom", "8 8 8"]);
            }
            let out = drr(dir.path(), &args);
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{flag} {value:?}: {err}");
            assert!(
                err.contains(flag),
                "{flag} {value:?}: the message must name {flag}: {err}"
            );
            assert!(!err.contains("panicked"), "{flag} {value:?}: {err}");
        }
    }
    // Labels come with a mask.
    for value in ["", "a", "1,,x", "1.5"] {
        let out = drr(
            dir.path(),
            &[
                "render",
                "-o",
                "never.png",
                "--mask",
                "m.nii",
                "--labels",
                value,
            ],
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "--labels {value:?}: {err}");
        assert!(err.contains("--labels"), "{err}");
    }
    assert_eq!(files_in(dir.path()), Vec::<String>::new());
}

#[test]
fn negative_values_reach_the_flags_that_take_them() {
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "render",
        "-o",
        "v.pfm",
        "--phantom",
        "8 8 8",
        "--dim",
        "6 8",
        "--isocenter",
        "-1 2 -3",
        "--image-center",
        "-0.5 4",
        "--gantry-angle",
        "-90",
        "--gantry-angle-spacing",
        "-10",
        "--num-angles",
        "1",
        "--vup",
        "0 0 -1",
        "--pose",
        "-5 0 0 -2 0 0",
    ];
    let out = drr(dir.path(), &args);
    assert_success(&out);
    let out = drr(
        dir.path(),
        &[
            "render",
            "-o",
            "w.pfm",
            "--phantom",
            "8 8 8",
            "--dim",
            "6 8",
            "--nrm",
            "-1 0 0",
        ],
    );
    assert_success(&out);
    assert_eq!(files_in(dir.path()), ["v.pfm", "w.pfm"]);
}

#[test]
fn scene_phantom_sizes_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    for dims in ["(0, 8, 8)", "(100000, 100000, 100000)"] {
        std::fs::write(
            dir.path().join("s.ron"),
            format!("(version: 1, volume: Phantom(dims: {dims}), views: [ConeBeam(dim: (8, 8))])"),
        )
        .unwrap();
        let out = drr(
            dir.path(),
            &["render", "--scene", "s.ron", "-o", "never.png"],
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains("s.ron") && err.contains("Phantom"), "{err}");
    }
    assert_eq!(files_in(dir.path()), ["s.ron"]);
}

// ---------------------------------------------------------------------------------------------
// No partial output

#[test]
fn unwritable_outputs_are_refused_before_rendering() {
    let dir = tempfile::tempdir().unwrap();
    for (args, flag) in [
        (&["-o", "v.bmp"][..], "--output"),
        (&["-o", "v"], "--output"),
        (&["-o", "no/such/dir/v.png"], "--output"),
        (&["-o", "v.png", "--trace", "no/such/dir/t.json"], "--trace"),
        (&["-o", "v.png", "--devices", "99"], "--devices"),
        (&["-o", "v.png", "--devices", "no such device"], "--devices"),
    ] {
        let mut all = vec!["render", "--phantom", "8 8 8", "--dim", "6 8"];
        all.extend(args);
        let out = drr(dir.path(), &all);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(flag), "{args:?}: {err}");
    }
    assert_eq!(files_in(dir.path()), Vec::<String>::new());
}

#[test]
fn a_failure_after_parsing_leaves_no_output() {
    let dir = tempfile::tempdir().unwrap();
    // A valid graph that cannot be placed: planning fails after every flag was accepted.
    std::fs::write(
        dir.path().join("g.ron"),
        r#"(version: 1, nodes: {
            "split": Decompose(),
            "march": RayMarch(),
            "sum": Composite(on: Name("no such device")),
        }, edges: [("split", "march"), ("march", "sum")])"#,
    )
    .unwrap();
    let out = drr(
        dir.path(),
        &[
            "render",
            "g.ron",
            "--phantom",
            "8 8 8",
            "--dim",
            "6 8",
            "-o",
            "v.png",
            "--trace",
            "t.json",
            "--geometry-sidecar",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no such device"),
        "{err}"
    );
    // A batch whose third view cannot be written (a directory holds its name): none is left,
    // nor the sidecars and trace written with them.
    std::fs::create_dir(dir.path().join("b0002.png")).unwrap();
    let out = drr(
        dir.path(),
        &[
            "render",
            "--phantom",
            "8 8 8",
            "--dim",
            "6 8",
            "--num-angles",
            "4",
            "-o",
            "b.png",
            "--trace",
            "t.json",
            "--geometry-sidecar",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("b0002.png"), "{err}");
    assert_eq!(files_in(dir.path()), ["b0002.png", "g.ron"]);
}

#[test]
fn write_batch_is_all_or_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let image = |v: f32| drr::Image {
        rows: 2,
        cols: 3,
        data: vec![v; 6],
        kind: drr::ImageKind::LineIntegral,
        window: None,
    };
    let images = [image(1.0), image(2.0), image(3.0)];
    std::fs::create_dir(dir.path().join("v0001.raw")).unwrap();
    let r = drr::output::write_batch(&dir.path().join("v.raw"), &images, &Default::default());
    assert!(r.unwrap_err().to_string().contains("v0001.raw"));
    assert_eq!(files_in(dir.path()), ["v0001.raw"]);
    // A non-finite view stops the batch before any file is written.
    let mut bad = images.clone();
    bad[2].data[4] = f32::NAN;
    let r = drr::output::write_batch(&dir.path().join("w.png"), &bad, &Default::default());
    assert!(r.unwrap_err().to_string().contains("w0002.png"));
    assert_eq!(files_in(dir.path()), ["v0001.raw"]);
}

// ---------------------------------------------------------------------------------------------
// Volume headers that claim more than their file holds

/// Allocations these reads may make: far below what the headers claim (gigabytes).
const SMALL_BYTES: usize = 64 << 20;

#[track_caller]
fn refused_small(path: &Path, needles: &[&str]) {
    let (r, peak) = peak_of(|| read_volume(path, &Quiet));
    let e = r.map(|v| v.dims).unwrap_err().to_string();
    for n in needles {
        assert!(e.contains(n), "{e:?} does not mention {n:?}");
    }
    assert!(
        peak < SMALL_BYTES,
        "{}: a {peak}-byte allocation for a claim the file cannot hold",
        path.display()
    );
}

#[test]
fn metaimage_and_nrrd_claims_beyond_the_file_allocate_nothing_for_them() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 10^9 float voxels (4 GB) claimed; 16 bytes present, raw and compressed.
    let mha = |extra: &str| {
        format!(
            "ObjectType = Image\nNDims = 3\nDimSize = 1000 1000 1000\nElementType = MET_FLOAT\n{extra}ElementDataFile = LOCAL\n"
        )
    };
    let nrrd = |encoding: &str| {
        format!(
            "NRRD0004\ntype: float\ndimension: 3\nsizes: 1000 1000 1000\nendian: little\nencoding: {encoding}\n\n"
        )
    };
    let cases: [(&str, Vec<u8>, &[&str]); 5] = [
        (
            "raw.mha",
            [mha("").into_bytes(), vec![0; 16]].concat(),
            &["truncated", "expected 4000000000 bytes"],
        ),
        (
            "z.mha",
            [mha("CompressedData = True\n").into_bytes(), zlib(&[0; 16])].concat(),
            &["truncated", "expected 4000000000 bytes, found 16"],
        ),
        (
            "raw.nrrd",
            [nrrd("raw").into_bytes(), vec![0; 16]].concat(),
            &["truncated", "expected 4000000000 bytes"],
        ),
        (
            "gz.nrrd",
            [nrrd("gzip").into_bytes(), gzip(&[0; 16])].concat(),
            &["truncated", "expected 4000000000 bytes, found 16"],
        ),
        (
            "txt.nrrd",
            [nrrd("text").into_bytes(), b"1 2 3".to_vec()].concat(),
            &["truncated", "found 3"],
        ),
    ];
    for (name, bytes, needles) in cases {
        let path = d.join(name);
        std::fs::write(&path, bytes).unwrap();
        refused_small(&path, &[&[name], needles].concat());
    }
}

#[test]
fn nifti_claims_beyond_the_file_allocate_nothing_for_them() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 32767^3 float64 voxels: 281 TB claimed.
    let big = Nii::new([32767; 3], 64, 64).bytes(&[0; 64]);
    std::fs::write(d.join("big.nii"), &big).unwrap();
    refused_small(
        &d.join("big.nii"),
        &["big.nii", "dim", "truncated voxel data: 64 of"],
    );
    std::fs::write(d.join("big.nii.gz"), gzip(&big)).unwrap();
    refused_small(
        &d.join("big.nii.gz"),
        &["big.nii.gz", "dim", "truncated voxel data: 64 of"],
    );
    // 1000^3 bytes (1 GB) in a gzip stream of a few KiB: memory follows the data that is there.
    let claim = Nii::new([1000; 3], 2, 8).bytes(&[0; 100_000]);
    std::fs::write(d.join("claim.nii.gz"), gzip(&claim)).unwrap();
    refused_small(
        &d.join("claim.nii.gz"),
        &[
            "claim.nii.gz",
            "truncated voxel data: 100000 of 1000000000 bytes",
        ],
    );
}

#[test]
fn nifti_bitpix_must_agree_with_datatype() {
    let dir = tempfile::tempdir().unwrap();
    for (datatype, bitpix) in [(16, 8), (4, 32), (2, 0), (64, -64)] {
        let path = dir.path().join(format!("b{datatype}_{bitpix}.nii"));
        std::fs::write(&path, Nii::new([2, 2, 2], datatype, bitpix).bytes(&[0; 64])).unwrap();
        let e = read_volume(&path, &Quiet).unwrap_err().to_string();
        assert!(
            e.contains("bitpix")
                && e.contains(&format!("{bitpix} contradicts datatype {datatype}")),
            "{e}"
        );
    }
}

/// A 2x2 CT slice of 16-bit `pixels` with the tags the DICOM tests here share; each adds
/// its own.
fn ct_2x2(pixels: Vec<u16>) -> InMemDicomObject {
    let mut o = InMemDicomObject::new_empty();
    put(&mut o, tags::SOP_CLASS_UID, VR::UI, uids::CT_IMAGE_STORAGE);
    put(&mut o, tags::SOP_INSTANCE_UID, VR::UI, "2.25.1");
    put(&mut o, tags::MODALITY, VR::CS, "CT");
    put(&mut o, tags::SERIES_INSTANCE_UID, VR::UI, "2.25.2");
    put(&mut o, tags::IMAGE_POSITION_PATIENT, VR::DS, "0\\0\\0");
    put(
        &mut o,
        tags::IMAGE_ORIENTATION_PATIENT,
        VR::DS,
        "1\\0\\0\\0\\1\\0",
    );
    put(&mut o, tags::ROWS, VR::US, 2u16);
    put(&mut o, tags::COLUMNS, VR::US, 2u16);
    put(&mut o, tags::PIXEL_SPACING, VR::DS, "1\\1");
    put(&mut o, tags::BITS_ALLOCATED, VR::US, 16u16);
    put(&mut o, tags::PIXEL_REPRESENTATION, VR::US, 0u16);
    put(
        &mut o,
        tags::PIXEL_DATA,
        VR::OW,
        PrimitiveValue::U16(pixels.into()),
    );
    o
}

#[test]
fn dicom_frame_counts_beyond_the_file_allocate_nothing_for_them() {
    let dir = tempfile::tempdir().unwrap();
    for frames in ["1000000000", "99999999999999"] {
        let mut o = ct_2x2(vec![0; 4]);
        put(&mut o, tags::SPACING_BETWEEN_SLICES, VR::DS, "1");
        put(&mut o, tags::NUMBER_OF_FRAMES, VR::IS, frames);
        let path = dicom::write(
            o,
            uids::EXPLICIT_VR_LITTLE_ENDIAN,
            &dir.path().join("multi.dcm"),
        );
        refused_small(
            &path,
            &[
                "multi.dcm",
                "NumberOfFrames",
                &format!("{frames} frames"),
                "do not fit",
            ],
        );
    }
}

#[test]
fn rescaling_that_makes_a_voxel_infinite_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    // int16 voxels of 30000 with scl_slope 1e38: 3e42 does not fit a float32.
    let mut h = Nii::new([2, 2, 2], 4, 16);
    h.scl_slope = 1e38;
    let mut voxels = vec![0u8; 16];
    voxels[6..8].copy_from_slice(&30000i16.to_le_bytes());
    let path = dir.path().join("scaled.nii");
    std::fs::write(&path, h.bytes(&voxels)).unwrap();
    let e = read_volume(&path, &Quiet).unwrap_err().to_string();
    assert!(
        e.contains("scaled.nii")
            && e.contains("data")
            && e.contains("(1, 1, 0)")
            && e.contains("not finite"),
        "{e}"
    );

    // The same through DICOM's RescaleSlope.
    let mut o = ct_2x2(vec![0, 0, 0, 7]);
    put(&mut o, tags::SLICE_THICKNESS, VR::DS, "1");
    put(&mut o, tags::BITS_STORED, VR::US, 16u16);
    put(&mut o, tags::RESCALE_SLOPE, VR::DS, "1e300");
    put(&mut o, tags::RESCALE_INTERCEPT, VR::DS, "0");
    let path = dicom::write(
        o,
        uids::EXPLICIT_VR_LITTLE_ENDIAN,
        &dir.path().join("scaled.dcm"),
    );
    let e = read_volume(&path, &Quiet).unwrap_err().to_string();
    assert!(
        e.contains("scaled.dcm") && e.contains("(1, 1, 0)") && e.contains("not finite"),
        "{e}"
    );
}

#[test]
fn a_bad_volume_file_exits_2_naming_file_and_field_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let header = "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n\
                  DimSize = 2 2 2\nElementSpacing = 1 1 1\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n";
    let mut nan = vec![0u8; 32];
    nan[20..24].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(
        dir.path().join("nan.mha"),
        [header.as_bytes(), &nan].concat(),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("short.mha"),
        [header.as_bytes(), &nan[..10]].concat(),
    )
    .unwrap();
    let zero = header.replace("ElementSpacing = 1 1 1", "ElementSpacing = 1 0 1");
    std::fs::write(
        dir.path().join("zero.mha"),
        [zero.as_bytes(), &[0u8; 32]].concat(),
    )
    .unwrap();
    for (file, needles) in [
        (
            "nan.mha",
            &["nan.mha", "data", "(1, 0, 1)", "not finite"][..],
        ),
        ("short.mha", &["short.mha", "truncated"]),
        ("zero.mha", &["zero.mha", "ElementSpacing"]),
    ] {
        let out = drr(
            dir.path(),
            &[
                "render", "-I", file, "--dim", "6 8", "-o", "v.png", "--trace", "t.json",
            ],
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{file}: {err}");
        assert!(
            needles.iter().all(|n| err.contains(n)) && !err.contains("panicked"),
            "{file}: {err}"
        );
    }
    assert_eq!(files_in(dir.path()), ["nan.mha", "short.mha", "zero.mha"]);
}

#[test]
fn dicom_value_lengths_beyond_the_file_allocate_nothing_for_them() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = InMemDicomObject::new_empty();
    put(&mut o, tags::SOP_CLASS_UID, VR::UI, uids::CT_IMAGE_STORAGE);
    put(&mut o, tags::SOP_INSTANCE_UID, VR::UI, "2.25.1");
    put(&mut o, tags::IMAGE_POSITION_PATIENT, VR::DS, "0\\0\\0");
    put(&mut o, tags::ROWS, VR::US, 2u16);
    put(&mut o, tags::COLUMNS, VR::US, 2u16);
    put(
        &mut o,
        tags::PIXEL_DATA,
        VR::OW,
        PrimitiveValue::U16(vec![0u16; 4].into()),
    );
    for (ts, name) in [
        (uids::EXPLICIT_VR_LITTLE_ENDIAN, "le"),
        (uids::IMPLICIT_VR_LITTLE_ENDIAN, "implicit"),
    ] {
        let path = dicom::write(o.clone(), ts, &dir.path().join(format!("{name}.dcm")));
        let bytes = std::fs::read(&path).unwrap();
        // PixelData (7FE0,0010) declaring 4,026,531,840 bytes; the file has 8.
        let pixel = bytes
            .windows(4)
            .rposition(|w| w == [0xE0, 0x7F, 0x10, 0x00])
            .unwrap();
        let len_at = if name == "le" { pixel + 8 } else { pixel + 4 };
        let mut big = bytes.clone();
        big[len_at..len_at + 4].copy_from_slice(&0xF000_0000u32.to_le_bytes());
        std::fs::write(&path, &big).unwrap();
        refused_small(
            &path,
            &[
                &format!("{name}.dcm"),
                "PixelData (7FE0,0010)",
                "declares 4026531840 bytes",
            ],
        );
        // The meta group's FileMetaInformationVersion (0002,0001), an OB, the same.
        let version = bytes
            .windows(6)
            .position(|w| w == [0x02, 0x00, 0x01, 0x00, b'O', b'B'])
            .unwrap();
        let mut big = bytes.clone();
        big[version + 8..version + 12].copy_from_slice(&0xF000_0000u32.to_le_bytes());
        std::fs::write(&path, &big).unwrap();
        refused_small(
            &path,
            &[
                &format!("{name}.dcm"),
                "(0002,0001)",
                "declares 4026531840 bytes",
            ],
        );
        // Rows (0028,0010), a US, 3 bytes long: the parser would read one number and go on
        // out of step with the elements.
        let rows = bytes
            .windows(4)
            .position(|w| w == [0x28, 0x00, 0x10, 0x00])
            .unwrap();
        let mut odd = bytes.clone();
        let len_at = if name == "le" { rows + 6 } else { rows + 4 };
        odd[len_at] = 3;
        std::fs::write(&path, &odd).unwrap();
        refused_small(
            &path,
            &[
                &format!("{name}.dcm"),
                "Rows (0028,0010)",
                "3 bytes is not a multiple of 2",
            ],
        );
    }
}
