//! What each fuzz target does with one input, and what it checks. Shared by the fuzz targets
//! (tests/fuzz/fuzz_targets) and by tests/fuzz_inputs.rs, which replays the seeds and every
//! input fuzzing found, so CI covers them without cargo-fuzz.
//!
//! Beyond "no panic, no hang, no huge allocation" (which the fuzzer itself watches), every
//! target checks the promise of the bad-input rules: a reader returns either a volume whose
//! data matches its shape and is finite, or an error naming the file; a graph either validates
//! (and plans, or fails planning with a message) or fails with problems that all carry
//! `line:col`.

use std::path::Path;
use std::sync::Arc;

use drr::io::{Quiet, ReadError};
use drr::volume::Volume;

/// Separates the files of one input in the multi-file targets (`detached`, `dicom_dir`).
pub const SEPARATOR: &[u8] = b"--next-file--";

/// Splits `data` at every [`SEPARATOR`].
pub fn split_files(data: &[u8]) -> Vec<&[u8]> {
    let mut files = Vec::new();
    let mut rest = data;
    while let Some(at) = rest.windows(SEPARATOR.len()).position(|w| w == SEPARATOR) {
        files.push(&rest[..at]);
        rest = &rest[at + SEPARATOR.len()..];
    }
    files.push(rest);
    files
}

/// Joins files into one input (the inverse of [`split_files`]).
pub fn join_files(files: &[&[u8]]) -> Vec<u8> {
    files.join(SEPARATOR)
}

/// A reader's result: a consistent volume, or an error that names a file under `dir`.
fn check_read(dir: &Path, result: Result<Volume, ReadError>) {
    match result {
        Ok(v) => {
            assert_eq!(
                v.data.len(),
                v.dims.iter().product::<usize>(),
                "data does not match dims {:?}",
                v.dims
            );
            assert!(
                v.data.iter().all(|x| x.is_finite()),
                "a non-finite voxel was accepted"
            );
            assert!(
                v.spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0),
                "spacing {:?}",
                v.spacing_mm
            );
            assert!(
                v.origin_mm.iter().all(|o| o.is_finite()),
                "origin {:?}",
                v.origin_mm
            );
        }
        Err(e) => {
            let message = e.to_string();
            assert!(
                message.contains(&dir.display().to_string()),
                "the error names no file: {message}"
            );
        }
    }
}

/// Writes `bytes` as `dir/name` and returns the path.
fn put(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).expect("write a fuzz input to the scratch directory");
    path
}

/// Empties `dir` (the multi-file targets start each input afresh).
fn clear(dir: &Path) {
    for entry in std::fs::read_dir(dir).expect("scratch directory").flatten() {
        let _ = std::fs::remove_file(entry.path());
    }
}

/// `graph`: a RON pipeline graph, parsed and validated; a valid one is printed and planned on
/// two simulated devices for a small volume.
pub fn graph(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match drr::parse_graph("fuzz.ron", text) {
        Ok(graph) => {
            let _ = graph.to_string();
            let (devices, subject) = plan_inputs();
            if let Ok(plan) = drr::engine::Plan::build(&graph, devices, &[1.0, 1.0], subject) {
                let _ = plan.to_string();
            }
        }
        Err(drr::DrrError::Graph(e)) => {
            let message = e.to_string();
            assert!(
                !e.problems().is_empty(),
                "an invalid graph with no problem listed: {message}"
            );
            let lines = text.lines().count().max(1) + 1;
            for p in e.problems() {
                let pos = p
                    .pos
                    .unwrap_or_else(|| panic!("a problem without line:col: {message}"));
                assert!(
                    pos.line >= 1 && pos.line <= lines && pos.col >= 1,
                    "{pos} is outside the file: {message}"
                );
                assert!(message.contains(&format!("fuzz.ron:{pos}: ")), "{message}");
            }
        }
        Err(e) => panic!("parse_graph failed with a non-graph error: {e}"),
    }
}

fn plan_inputs() -> (
    &'static [drr::engine::DeviceInfo],
    &'static drr::vocab::Subject,
) {
    use std::sync::OnceLock;
    static DEVICES: OnceLock<Vec<drr::engine::DeviceInfo>> = OnceLock::new();
    static SUBJECT: OnceLock<drr::vocab::Subject> = OnceLock::new();
    let devices = DEVICES.get_or_init(|| {
        use drr::engine::backend::sim::SimDevice;
        drr::open_simulated(vec![SimDevice::gpu("sim gpu"), SimDevice::cpu("sim cpu")])
            .devices()
            .to_vec()
    });
    let subject = SUBJECT.get_or_init(|| drr::vocab::Subject {
        volume: Arc::new(drr::phantom::thorax([12, 10, 8])),
        detector: [16, 16],
    });
    (devices, subject)
}

/// Reads the input of reader target `target` (every target but `graph`), with `dir` as its
/// scratch directory; None for an input the target skips.
pub fn read(target: &str, dir: &Path, data: &[u8]) -> Option<Result<Volume, ReadError>> {
    Some(match target {
        // One `.mha` file (header and, with `LOCAL`, its voxels).
        "metaimage" => drr::io::metaimage::read(&put(dir, "fuzz.mha", data), &Quiet),
        // One `.nrrd` file (header and attached voxels).
        "nrrd" => drr::io::nrrd::read(&put(dir, "fuzz.nrrd", data), &Quiet),
        // A header and its raw data file `data.raw`. The first byte picks the header's format
        // (even: MetaImage `.mhd`, odd: NRRD `.nhdr`); the rest is the header, SEPARATOR, then
        // the data file's bytes.
        "detached" => {
            let (&mode, rest) = data.split_first()?;
            let files = split_files(rest);
            clear(dir);
            put(dir, "data.raw", files.get(1).copied().unwrap_or_default());
            if mode % 2 == 0 {
                drr::io::metaimage::read(&put(dir, "fuzz.mhd", files[0]), &Quiet)
            } else {
                drr::io::nrrd::read(&put(dir, "fuzz.nhdr", files[0]), &Quiet)
            }
        }
        // The first byte picks how the rest is stored: 0 as a `.nii`, 1 gzip-compressed here as
        // a `.nii.gz` (so the header is fuzzed through the gzip path), 2 as a `.nii.gz` as it
        // is (so the gzip decoder meets corrupt streams).
        "nifti" => {
            use std::io::Write;
            let (&mode, rest) = data.split_first()?;
            let path = match mode % 3 {
                0 => put(dir, "fuzz.nii", rest),
                1 => {
                    let mut gz =
                        flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
                    gz.write_all(rest).expect("gzip in memory");
                    put(dir, "fuzz.nii.gz", &gz.finish().expect("gzip in memory"))
                }
                _ => put(dir, "fuzz.nii.gz", rest),
            };
            drr::io::nifti::read(&path, &Quiet)
        }
        // One DICOM file (single- or multi-frame).
        "dicom" => drr::io::dicom::read(&put(dir, "fuzz.dcm", data), &Quiet),
        // A series directory of up to 8 files, separated by SEPARATOR.
        "dicom_dir" => {
            clear(dir);
            for (k, file) in split_files(data).into_iter().take(8).enumerate() {
                put(dir, &format!("{k}.dcm"), file);
            }
            drr::io::dicom::read(dir, &Quiet)
        }
        other => panic!("no reader target `{other}`"),
    })
}

/// Every target by name, for the replay test.
pub const TARGETS: &[&str] = &[
    "graph",
    "metaimage",
    "nrrd",
    "detached",
    "nifti",
    "dicom",
    "dicom_dir",
];

/// Runs target `name` on `data`, with `dir` as its scratch directory, and checks the outcome.
pub fn run(name: &str, dir: &Path, data: &[u8]) {
    if name == "graph" {
        graph(data);
    } else if let Some(result) = read(name, dir, data) {
        check_read(dir, result);
    }
}
