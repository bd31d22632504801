//! How errors reach the user (issues 16 and 18): scene files are told at `file:line:col` by the
//! field's name in the file, flags by the flag's name; a file whose content disagrees with its
//! name is told what it looks like; a graph's root causes come before their knock-on problems;
//! bad input exits 2, a failed run (a non-finite image) exits 1; `?` converts every layer's
//! error into `DrrError`.

use std::path::Path;

use drr::DrrError;
use drr::io::{Content, Quiet, ReadError, read_volume};
use drr::scene::{SceneError, SceneFile};

use crate::common::binary::{drr, files_in};
use crate::common::header::mha_text;

/// Runs `drr args...` in `dir`: (exit status, stderr).
fn run(dir: &Path, args: &[&str]) -> (Option<i32>, String) {
    let out = drr(dir, args);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The 1-based line and column of the first `needle` in `text`.
fn line_col(text: &str, needle: &str) -> (usize, usize) {
    let at = text.find(needle).expect(needle);
    let line = text[..at].matches('\n').count() + 1;
    let col = at - text[..at].rfind('\n').map_or(0, |n| n + 1) + 1;
    (line, col)
}

const SCENE: &str = "(
    version: 1,
    volume: Phantom(dims: (8, 8, 8)),
    views: [
        ConeBeam(dim: (8, 8)),
        ConeBeam(dim: (8, 8), sad_mm: -1.0),
    ],
)";

#[test]
fn a_bad_scene_field_is_told_at_its_line_and_column_by_its_name() {
    // The library: the field, where the file spells it, and the geometry error as its source.
    let e = SceneFile::parse("s.ron", SCENE).unwrap_err();
    let (line, col) = line_col(SCENE, "sad_mm");
    let SceneError::View {
        index, pos, source, ..
    } = &e
    else {
        panic!("{e:?}")
    };
    assert_eq!(*index, 1);
    assert_eq!(source.field(), Some("sad_mm"));
    let pos = pos.expect("a position");
    assert_eq!((pos.line, pos.col), (line, col), "{e}");
    assert_eq!(
        e.to_string(),
        format!("s.ron:{line}:{col}: views[1].sad_mm -1 must be positive and finite")
    );
    assert!(DrrError::from(e).is_bad_input());

    // The CLI prints it as it is: no flag names, exit status 2, nothing written.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("s.ron"), SCENE).unwrap();
    let (code, err) = run(dir.path(), &["render", "--scene", "s.ron", "-o", "v.png"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains(&format!(":{line}:{col}: views[1].sad_mm -1")),
        "{err}"
    );
    assert!(!err.contains("--sad"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(files_in(dir.path()), ["s.ron"]);
}

#[test]
fn other_scene_problems_have_their_positions_too() {
    for (text, needle, message) in [
        (
            "(version: 7, volume: Phantom(dims: (8, 8, 8)), views: [ConeBeam()])",
            "version",
            "unknown scene version 7",
        ),
        (
            "(version: 1,\n volume: Phantom(dims: (8, 8, 8)),\n views: [])",
            "views",
            "the scene has no views",
        ),
        (
            "(version: 1,\n volume: Phantom(dims: (0, 8, 8)),\n views: [ConeBeam()])",
            "dims",
            "Phantom(dims: ...)",
        ),
        (
            "(version: 1,\n volume: Phantom(dims: (8, 8, 8)),\n views: [ConeBeam(\n  dim: (8, 8), detector_size_mm: (300.0, 0.0))])",
            "detector_size_mm",
            "views[0].detector_size_mm[1] 0 must be positive and finite",
        ),
    ] {
        let e = SceneFile::parse("s.ron", text).unwrap_err();
        let (line, col) = line_col(text, needle);
        let shown = e.to_string();
        assert!(
            shown.starts_with(&format!("s.ron:{line}:{col}: ")),
            "{text}\n{shown}"
        );
        assert!(shown.contains(message), "{shown}");
    }
    // Not RON at all: ron's position.
    let e = SceneFile::parse("s.ron", "(version: 1,\n views: [ConeBeam(dim: (8 8))])").unwrap_err();
    assert!(matches!(e, SceneError::Parse { pos: Some(_), .. }), "{e:?}");
    assert!(e.to_string().starts_with("s.ron:2:"), "{e}");
}

#[test]
fn a_bad_flag_is_told_by_the_flag_not_the_field() {
    let dir = tempfile::tempdir().unwrap();
    for (args, flag) in [
        (&["--sad", "-1"][..], "--sad"),
        (&["--detector-size", "300 0"], "--detector-size"),
        (&["--step", "0"], "--step"),
    ] {
        let mut all = vec![
            "render",
            "--phantom",
            "8 8 8",
            "--dim",
            "8 8",
            "-o",
            "v.png",
        ];
        all.extend(args);
        let (code, err) = run(dir.path(), &all);
        assert_eq!(code, Some(2), "{args:?}: {err}");
        assert!(err.contains(flag), "{args:?}: {err}");
        assert!(
            !err.contains("sad_mm")
                && !err.contains("detector_size_mm")
                && !err.contains("step_voxels"),
            "{args:?}: {err}"
        );
    }
    assert_eq!(files_in(dir.path()), Vec::<String>::new());
}

#[test]
fn a_file_whose_content_disagrees_with_its_name_says_what_it_looks_like() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &[u8], &str)] = &[
        (
            "ct.nii.gz",
            b"ObjectType = Image\nNDims = 3\n",
            "which looks like a MetaImage header",
        ),
        (
            "notes.nii.gz",
            b"patient 12, chest\n",
            "which looks like plain text",
        ),
        (
            "scan.dcm",
            b"<!DOCTYPE html>\n<html><body>404</body></html>\n",
            "which looks like an HTML page",
        ),
        ("empty.nii", b"", "it is empty"),
        ("ct.mha", b"PK\x03\x04\x14\0\0\0", "ZIP archive"),
    ];
    for (name, bytes, looks) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let e = read_volume(&path, &Quiet).unwrap_err();
        assert!(matches!(e, ReadError::Content { .. }), "{name}: {e:?}");
        let shown = e.to_string();
        assert!(
            shown.contains(name) && shown.contains(looks),
            "{name}: {shown}"
        );
        let (code, err) = run(dir.path(), &["render", "-I", name, "-o", "v.png"]);
        assert_eq!(code, Some(2), "{name}: {err}");
        assert!(err.contains(looks), "{name}: {err}");
    }
    // A known format under a wrong name is read by its content... or told which it is.
    let meta = Content::of(b"ObjectType = Image\n");
    assert_eq!(meta.format(), Some(drr::io::Format::MetaImage));
    assert!(!dir.path().join("v.png").exists());
}

/// A MetaImage volume of 8^3 float voxels of `value`, spacing 10 mm.
fn float_volume(dir: &Path, value: f32) {
    let header = mha_text(&[
        ("ObjectType", "Image"),
        ("NDims", "3"),
        ("DimSize", "8 8 8"),
        ("ElementSpacing", "10 10 10"),
        ("ElementType", "MET_FLOAT"),
        ("ElementDataFile", "LOCAL"),
    ]);
    let mut bytes = header.into_bytes();
    for _ in 0..512 {
        bytes.extend(value.to_le_bytes());
    }
    std::fs::write(dir.join("hot.mha"), bytes).unwrap();
}

#[test]
fn a_non_finite_image_is_a_run_failure_exit_1_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    // Finite voxels whose line integrals overflow f32: the input is valid, the run fails.
    float_volume(dir.path(), 3.0e38);
    let (code, err) = run(
        dir.path(),
        &[
            "render",
            "-I",
            "hot.mha",
            "--hu-conversion",
            "none",
            "--dim",
            "8 8",
            "-o",
            "v.npy",
        ],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("not finite"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(files_in(dir.path()), ["hot.mha"]);
    // And the classification itself.
    let e = DrrError::NonFinitePixel {
        row: 0,
        col: 0,
        value: f32::INFINITY,
    };
    assert!(!e.is_bad_input());
}

#[test]
fn graph_root_causes_come_before_their_knock_on_problems() {
    let text = r#"(
    version: 1,
    nodes: {
        "split": Decompose(bricks_per_device: 1),
        "march": RayMarch(model: Trilinear, step_voxels: 0.5),
        "sum": Composite(on: Auto),
        "film": GlobalFilter(ops: []),
    },
    edges: [("split", "mrch"), ("mrch", "sum"), ("sum", "film")],
)"#;
    let Err(DrrError::Graph(e)) = drr::parse_graph("bad.ron", text) else {
        panic!("expected a graph error")
    };
    let all = e.problems();
    let message = e.to_string();
    assert!(all.len() >= 3, "{message}");
    assert!(
        all[0].message.contains("unknown node `mrch`") && all[0].follows_from.is_none(),
        "{message}"
    );
    // Every root cause precedes every knock-on one, and each knock-on names its cause.
    let first_knock_on = all
        .iter()
        .position(|p| p.follows_from.is_some())
        .unwrap_or_else(|| panic!("no knock-on problem:\n{message}"));
    assert!(
        all[first_knock_on..]
            .iter()
            .all(|p| p.follows_from.is_some()),
        "{message}"
    );
    assert!(
        all[first_knock_on..]
            .iter()
            .any(|p| p.message.contains("march") && p.message.contains("not connected")),
        "{message}"
    );
    let (line, col) = line_col(text, "\"split\", \"mrch\"");
    assert!(
        message.contains(&format!("note: follows from the edge at {line}:{col}")),
        "{message}"
    );
}

#[test]
fn question_mark_converts_every_layer_into_drr_error() {
    fn render_scene(dir: &Path) -> Result<(), DrrError> {
        let scene = SceneFile::parse("s.ron", SCENE)?;
        let _ = scene;
        let _volume = read_volume(&dir.join("missing.nii"), &Quiet)?;
        Ok(())
    }
    fn read(dir: &Path) -> Result<drr::Volume, DrrError> {
        Ok(read_volume(&dir.join("missing.nii"), &Quiet)?)
    }
    fn write(image: &drr::Image) -> Result<String, DrrError> {
        Ok(drr::output::write_image(Path::new("x.bmp"), image)?)
    }
    let dir = tempfile::tempdir().unwrap();
    let e = render_scene(dir.path()).unwrap_err();
    assert!(matches!(e, DrrError::Scene(_)), "{e:?}");
    let e = read(dir.path()).unwrap_err();
    assert!(matches!(e, DrrError::Read(ReadError::Io { .. })), "{e:?}");
    assert!(e.is_bad_input());
    // The io::Error is kept as the source, not flattened into text.
    let source = std::error::Error::source(&e).and_then(|s| {
        s.downcast_ref::<std::io::Error>()
            .or_else(|| s.source()?.downcast_ref())
    });
    assert_eq!(
        source.map(|s| s.kind()),
        Some(std::io::ErrorKind::NotFound),
        "{e:?}"
    );
    let image = drr::Image {
        rows: 1,
        cols: 1,
        kind: drr::ImageKind::LineIntegral,
        window: None,
        data: vec![0.0],
    };
    let e = write(&image).unwrap_err();
    assert!(matches!(e, DrrError::Output(_)), "{e:?}");
    assert!(
        e.is_bad_input(),
        "an unknown extension is the caller's to fix"
    );
}
