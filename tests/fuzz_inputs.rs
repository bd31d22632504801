//! The fuzz targets' inputs, replayed in CI: every seed (tests/fuzz/seeds/TARGET) and every
//! input fuzzing found a bug with (tests/fuzz/regressions/TARGET) goes through the same harness
//! and checks as under cargo-fuzz (tests/fuzz/src/harness.rs), so a fixed crash stays fixed
//! without a fuzzer installed.
//!
//! `cargo test --release --test fuzz_inputs -- --ignored` rewrites the hand-made seeds (the
//! named files; the hash-named ones are the minimised corpora fuzzing grew from them).

#[path = "it/common/compress.rs"]
mod compress;
#[path = "it/common/dicom.rs"]
mod dicom;
#[path = "fuzz/src/harness.rs"]
mod harness;
#[path = "it/common/header.rs"]
mod header;
#[path = "it/common/nifti.rs"]
mod nifti;
use compress::{gzip, zlib};
use dicom::{ds, put};
use header::{edited, mha_text, shorts};
use nifti::Nii;

use std::path::{Path, PathBuf};

use dicom_core::VR;
use dicom_core::value::PrimitiveValue;
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use drr::volume::{Units, Volume};

// The largest single allocation each test thread makes: the fuzz targets abort on one over
// 256 MiB (tests/fuzz/src/lib.rs), and so does the replay, so an input that once made a reader
// size memory by a header's claim keeps failing here if the check goes.

const MAX_ALLOC_BYTES: usize = 256 << 20;

#[path = "it/common/peak.rs"]
mod peak;

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz")
}

fn inputs(kind: &str, target: &str) -> Vec<PathBuf> {
    let dir = fuzz_dir().join(kind).join(target);
    let mut files: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(entries) => entries
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_file())
            .collect(),
        Err(_) => Vec::new(),
    };
    files.sort();
    files
}

#[test]
fn every_seed_and_regression_passes_its_target() {
    let mut seen = 0;
    for target in harness::TARGETS {
        let seeds = inputs("seeds", target);
        assert!(
            !seeds.is_empty(),
            "tests/fuzz/seeds/{target} holds no seeds"
        );
        for path in seeds.iter().chain(&inputs("regressions", target)) {
            let scratch = tempfile::tempdir().unwrap();
            let data = std::fs::read(path).unwrap();
            let (run, peak) = peak::peak_of(|| {
                std::panic::catch_unwind(|| harness::run(target, scratch.path(), &data))
            });
            assert!(
                run.is_ok(),
                "{target}: {} fails (replay: cargo fuzz run {target} {0})",
                path.display()
            );
            assert!(
                peak <= MAX_ALLOC_BYTES,
                "{target}: {} allocates {peak} bytes at once",
                path.display()
            );
            seen += 1;
        }
    }
    assert!(seen > 0);
}

/// The hand-made seeds that are valid inputs (all but the `bad-` ones) must read: a reader
/// change that starts refusing them would leave the fuzzer exploring error paths only.
#[test]
fn hand_made_reader_seeds_are_valid_volumes() {
    for target in harness::TARGETS.iter().filter(|t| **t != "graph") {
        for (name, _) in seeds_of(target)
            .iter()
            .filter(|(n, _)| !n.starts_with("bad-"))
        {
            let path = fuzz_dir().join("seeds").join(target).join(name);
            let data = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let scratch = tempfile::tempdir().unwrap();
            let read = harness::read(target, scratch.path(), &data).expect("a reader input");
            read.unwrap_or_else(|e| panic!("seed {}: {e}", path.display()));
        }
    }
}

#[test]
#[ignore = "rewrites tests/fuzz/seeds; run by hand"]
fn write_seeds() {
    for target in harness::TARGETS.iter().filter(|t| **t != "graph") {
        let dir = fuzz_dir().join("seeds").join(target);
        std::fs::create_dir_all(&dir).unwrap();
        for (name, bytes) in seeds_of(target) {
            std::fs::write(dir.join(name), bytes).unwrap();
        }
    }
}

/// The hand-made seeds of a reader target: small valid files in each variant the reader
/// knows, and a few near misses (`bad-`).
fn seeds_of(target: &str) -> Vec<(String, Vec<u8>)> {
    let s = |name: &str, bytes: Vec<u8>| (name.to_string(), bytes);
    match target {
        "metaimage" => vec![
            s("short", [mha(&[]).into_bytes(), shorts()].concat()),
            s(
                "zlib-float",
                via_file("v.mha", |p| {
                    drr::io::metaimage::write(p, &small_volume(), true).unwrap()
                }),
            ),
            s(
                "float",
                via_file("v.mha", |p| {
                    drr::io::metaimage::write(p, &small_volume(), false).unwrap()
                }),
            ),
            s(
                "msb-uchar-2d",
                [
                    mha_text(&[
                        ("NDims", "2"),
                        ("DimSize", "3 2"),
                        ("ElementSpacing", "0.5 2"),
                        ("Offset", "-1 4"),
                        ("TransformMatrix", "0 1 -1 0"),
                        ("ElementByteOrderMSB", "True"),
                        ("ElementType", "MET_UCHAR"),
                        ("HeaderSize", "-1"),
                        ("ElementDataFile", "LOCAL"),
                    ])
                    .into_bytes(),
                    vec![1, 2, 3, 4, 5, 6],
                ]
                .concat(),
            ),
            s(
                "double-sized-zlib",
                [
                    mha(&[
                        ("ElementType", Some("MET_DOUBLE")),
                        ("CompressedData", Some("True")),
                        (
                            "CompressedDataSize",
                            Some(&zlib(&doubles()).len().to_string()),
                        ),
                    ])
                    .into_bytes(),
                    zlib(&doubles()),
                ]
                .concat(),
            ),
            s(
                "bad-truncated",
                [
                    mha(&[("ElementType", Some("MET_INT"))]).into_bytes(),
                    shorts(),
                ]
                .concat(),
            ),
        ],
        "nrrd" => vec![
            s("short", nrrd(&[], &shorts())),
            s(
                "gzip-float",
                via_file("v.nrrd", |p| {
                    drr::io::nrrd::write(p, &small_volume(), true).unwrap()
                }),
            ),
            s(
                "float",
                via_file("v.nrrd", |p| {
                    drr::io::nrrd::write(p, &small_volume(), false).unwrap()
                }),
            ),
            s(
                "text-spacings",
                nrrd(
                    &[
                        ("space directions", None),
                        ("space", None),
                        ("type", Some("int")),
                        ("encoding", Some("text")),
                        ("spacings", Some("1 2 0.5")),
                        ("axis mins", Some("-1 0 3")),
                        ("centers", Some("cell node cell")),
                        ("line skip", Some("1")),
                    ],
                    b"a comment line\n1 2 3 4\n5 6 7 -8\n",
                ),
            ),
            s(
                "ras-2d-big",
                nrrd(
                    &[
                        ("dimension", Some("2")),
                        ("sizes", Some("2 3")),
                        ("space", Some("right-anterior-superior")),
                        ("space directions", Some("(0,1.5,0) (0,0,-1)")),
                        ("kinds", Some("domain domain")),
                        ("endian", Some("big")),
                        ("type", Some("unsigned short")),
                        ("byte skip", Some("2")),
                    ],
                    &[0, 0, 0, 1, 0, 2, 0, 3, 0, 4, 0, 5, 0, 6],
                ),
            ),
            s(
                "bad-kinds",
                nrrd(&[("kinds", Some("vector domain domain"))], &shorts()),
            ),
        ],
        "detached" => vec![
            s(
                "mhd-raw",
                detached(
                    0,
                    mha(&[("ElementDataFile", Some("data.raw"))]).as_bytes(),
                    &shorts(),
                ),
            ),
            s(
                "mhd-header-size",
                detached(
                    0,
                    mha(&[
                        ("HeaderSize", Some("4")),
                        ("ElementDataFile", Some("data.raw")),
                    ])
                    .as_bytes(),
                    &[vec![9; 4], shorts()].concat(),
                ),
            ),
            s(
                "mhd-zlib",
                detached(
                    0,
                    mha(&[
                        ("CompressedData", Some("True")),
                        ("ElementDataFile", Some("data.raw")),
                    ])
                    .as_bytes(),
                    &zlib(&shorts()),
                ),
            ),
            s(
                "nhdr-raw-at-end",
                detached(
                    1,
                    &nrrd(
                        &[("data file", Some("data.raw")), ("byte skip", Some("-1"))],
                        &[],
                    ),
                    &[vec![7; 5], shorts()].concat(),
                ),
            ),
            s(
                "nhdr-gzip",
                detached(
                    1,
                    &nrrd(
                        &[("data file", Some("data.raw")), ("encoding", Some("gzip"))],
                        &[],
                    ),
                    &gzip(&shorts()),
                ),
            ),
        ],
        "nifti" => {
            let values: Vec<u8> = (0..8)
                .flat_map(|v| (v as f32 * 0.5 - 1.0).to_le_bytes())
                .collect();
            let mut sform = nii([2, 2, 2], 16, 32);
            sform.sform_code = 1;
            sform.srow = [
                [-0.8, 0.0, 0.1, 10.0],
                [0.0, 0.9, 0.0, -5.0],
                [0.0, 0.0, 2.0, 3.0],
            ];
            let mut qform = nii([3, 2, 1], 4, 16);
            qform.qform_code = 1;
            qform.quatern = [0.0, 0.0, 0.70710677];
            qform.qoffset = [1.0, 2.0, 3.0];
            qform.pixdim[0] = -1.0;
            qform.scl_slope = 2.0;
            qform.scl_inter = -1024.0;
            let shorts6: Vec<u8> = (0..6i16).flat_map(|v| (v * 7).to_le_bytes()).collect();
            let mut four_d = nii([2, 1, 2], 2, 8);
            four_d.dim[0] = 4;
            four_d.xyzt_units = 1;
            let gz_file = gzip(&four_d.bytes(&[1, 2, 3, 4]));
            vec![
                s("sform-float", [vec![0], sform.bytes(&values)].concat()),
                s("qform-short-gz", [vec![1], qform.bytes(&shorts6)].concat()),
                s("4d-uchar-file-gz", [vec![2], gz_file].concat()),
                s("big-endian-double", [vec![0], big_endian_nifti()].concat()),
            ]
        }
        "dicom" => vec![
            s("explicit-le-16", Slice::new("1.1", 0, [0.0; 3]).bytes()),
            s("implicit-le-8-signed", {
                let mut sl = Slice::new("1.1", 0, [1.0, 2.0, 3.0]);
                sl.ts = uids::IMPLICIT_VR_LITTLE_ENDIAN;
                sl.bits = (8, 7);
                sl.signed = true;
                sl.bytes()
            }),
            s("explicit-be-32", {
                let mut sl = Slice::new("1.1", 0, [0.0; 3]);
                sl.ts = "1.2.840.10008.1.2.2";
                sl.bits = (32, 20);
                sl.orientation = [0.0, 1.0, 0.0, 0.0, 0.0, -1.0];
                sl.bytes()
            }),
            s("legacy-multiframe", {
                let sl = Slice::new("1.1", 0, [0.0; 3]);
                let mut o = sl.build_frames(3);
                put(&mut o, tags::SPACING_BETWEEN_SLICES, VR::DS, "1.5");
                put(&mut o, tags::NUMBER_OF_FRAMES, VR::IS, "3");
                dicom_bytes(o, sl.ts)
            }),
            s("enhanced-multiframe", enhanced_multiframe()),
        ],
        "dicom_dir" => {
            let slices = |uid: &str, n: usize, tilt: f64| -> Vec<Vec<u8>> {
                (0..n)
                    .map(|k| Slice::new(uid, k, [0.0, tilt * k as f64, 2.0 * k as f64]).bytes())
                    .collect()
            };
            let join = |files: &[Vec<u8>]| {
                harness::join_files(&files.iter().map(Vec::as_slice).collect::<Vec<_>>())
            };
            let mut shuffled = slices("1.2", 4, 0.0);
            shuffled.swap(0, 3);
            let mixed = [slices("1.1", 2, 0.0), slices("2.2", 1, 0.0)].concat();
            let mut gap = slices("1.1", 4, 0.0);
            gap.remove(2);
            vec![
                s("series-3", join(&slices("1.1", 3, 0.0))),
                s(
                    "tilted-shuffled-4",
                    join(&{
                        let mut t = slices("1.3", 4, 0.5);
                        t.swap(1, 2);
                        t
                    }),
                ),
                s("shuffled-4", join(&shuffled)),
                s("bad-mixed-series", join(&mixed)),
                s("bad-gap", join(&gap)),
                s(
                    "junk-and-slices",
                    join(&[vec![b"not dicom".to_vec()], slices("1.1", 2, 0.0)].concat()),
                ),
            ]
        }
        other => panic!("no seeds for {other}"),
    }
}

fn small_volume() -> Volume {
    let direction = [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]];
    let data = (0..12).map(|v| v as f32 * 0.25 - 1.0).collect();
    Volume::new(
        [3, 2, 2],
        [0.5, 1.0, 2.0],
        [-1.0, 2.0, 3.5],
        direction,
        Units::Hounsfield,
        data,
    )
    .unwrap()
}

/// The bytes a writer puts in a file.
fn via_file(name: &str, write: impl FnOnce(&Path)) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    write(&p);
    std::fs::read(p).unwrap()
}

fn doubles() -> Vec<u8> {
    (0..8)
        .flat_map(|v| (v as f64 * 1.5).to_le_bytes())
        .collect()
}

/// A 2x2x2 MET_SHORT `.mha` header as ITK writes it, edited (`None` removes a field).
fn mha(edits: &[(&str, Option<&str>)]) -> String {
    let base = [
        ("ObjectType", "Image"),
        ("NDims", "3"),
        ("BinaryData", "True"),
        ("BinaryDataByteOrderMSB", "False"),
        ("CompressedData", "False"),
        ("TransformMatrix", "1 0 0 0 0.8 0.6 0 -0.6 0.8"),
        ("Offset", "-3 2.5 10"),
        ("ElementSpacing", "1 1.5 2"),
        ("DimSize", "2 2 2"),
        ("ElementType", "MET_SHORT"),
        ("ElementDataFile", "LOCAL"),
    ];
    mha_text(&edited(&base, edits))
}

/// A 2x2x2 little-endian short NRRD, edited, with `data` attached.
fn nrrd(edits: &[(&str, Option<&str>)], data: &[u8]) -> Vec<u8> {
    let base = [
        ("type", "short"),
        ("dimension", "3"),
        ("space", "left-posterior-superior"),
        ("sizes", "2 2 2"),
        ("space directions", "(1,0,0) (0,0.8,0.6) (0,-1.2,1.6)"),
        ("kinds", "domain domain domain"),
        ("endian", "little"),
        ("encoding", "raw"),
        ("space origin", "(-3,2.5,10)"),
    ];
    let header: String = edited(&base, edits)
        .iter()
        .map(|(k, v)| format!("{k}: {v}\n"))
        .collect();
    [
        b"NRRD0004\n# seed\n".to_vec(),
        header.into_bytes(),
        b"\n".to_vec(),
        data.to_vec(),
    ]
    .concat()
}

fn detached(mode: u8, header: &[u8], data: &[u8]) -> Vec<u8> {
    [vec![mode], harness::join_files(&[header, data])].concat()
}

/// The test writer's header with the seeds' anisotropic spacing.
fn nii(dims: [usize; 3], datatype: i16, bitpix: i16) -> Nii {
    let mut n = Nii::new(dims, datatype, bitpix);
    n.pixdim = [1.0, 1.0, 1.2, 2.5, 0.0, 0.0, 0.0, 0.0];
    n
}

/// A big-endian NIfTI-1 file: 2x1x1 float64, pixdim only.
fn big_endian_nifti() -> Vec<u8> {
    let mut h = vec![0u8; 348];
    let put = |h: &mut Vec<u8>, at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
    put(&mut h, 0, &348i32.to_be_bytes());
    for (k, d) in [3i16, 2, 1, 1, 1, 1, 1, 1].iter().enumerate() {
        put(&mut h, 40 + 2 * k, &d.to_be_bytes());
    }
    put(&mut h, 70, &64i16.to_be_bytes());
    put(&mut h, 72, &64i16.to_be_bytes());
    for (k, p) in [1.0f32, 0.5, 0.5, 3.0].iter().enumerate() {
        put(&mut h, 76 + 4 * k, &p.to_be_bytes());
    }
    put(&mut h, 108, &352f32.to_be_bytes());
    h[123] = 2;
    put(&mut h, 344, b"n+1\0");
    h.extend_from_slice(&[0, 0, 0, 0]);
    h.extend_from_slice(&(-1000.0f64).to_be_bytes());
    h.extend_from_slice(&40.0f64.to_be_bytes());
    h
}

/// One small CT slice (3 rows x 2 columns).
struct Slice {
    series: String,
    instance: usize,
    position: [f64; 3],
    orientation: [f64; 6],
    /// (BitsAllocated, BitsStored).
    bits: (u16, u16),
    signed: bool,
    ts: &'static str,
}

impl Slice {
    fn new(series: &str, instance: usize, position: [f64; 3]) -> Slice {
        Slice {
            series: series.into(),
            instance,
            position,
            orientation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            bits: (16, 12),
            signed: false,
            ts: uids::EXPLICIT_VR_LITTLE_ENDIAN,
        }
    }

    fn build_frames(&self, frames: usize) -> InMemDicomObject {
        let mut o = InMemDicomObject::new_empty();
        put(&mut o, tags::SOP_CLASS_UID, VR::UI, uids::CT_IMAGE_STORAGE);
        put(
            &mut o,
            tags::SOP_INSTANCE_UID,
            VR::UI,
            format!("2.25.{}", self.instance + 1000),
        );
        put(&mut o, tags::MODALITY, VR::CS, "CT");
        put(
            &mut o,
            tags::SERIES_INSTANCE_UID,
            VR::UI,
            self.series.as_str(),
        );
        put(&mut o, tags::SLICE_THICKNESS, VR::DS, "2");
        put(
            &mut o,
            tags::IMAGE_POSITION_PATIENT,
            VR::DS,
            ds(&self.position),
        );
        put(
            &mut o,
            tags::IMAGE_ORIENTATION_PATIENT,
            VR::DS,
            ds(&self.orientation),
        );
        put(&mut o, tags::SAMPLES_PER_PIXEL, VR::US, 1u16);
        put(
            &mut o,
            tags::PHOTOMETRIC_INTERPRETATION,
            VR::CS,
            "MONOCHROME2",
        );
        put(&mut o, tags::ROWS, VR::US, 3u16);
        put(&mut o, tags::COLUMNS, VR::US, 2u16);
        put(&mut o, tags::PIXEL_SPACING, VR::DS, ds(&[0.7, 0.9]));
        put(&mut o, tags::BITS_ALLOCATED, VR::US, self.bits.0);
        put(&mut o, tags::BITS_STORED, VR::US, self.bits.1);
        put(&mut o, tags::HIGH_BIT, VR::US, self.bits.1 - 1);
        put(
            &mut o,
            tags::PIXEL_REPRESENTATION,
            VR::US,
            self.signed as u16,
        );
        put(&mut o, tags::RESCALE_INTERCEPT, VR::DS, ds(&[-1024.0]));
        put(&mut o, tags::RESCALE_SLOPE, VR::DS, ds(&[1.0]));
        let n = 6 * frames;
        let value = |k: usize| (k * 37 + self.instance * 5) as u32;
        let pixels = match self.bits.0 {
            8 => PrimitiveValue::U8((0..n).map(|k| value(k) as u8).collect()),
            16 => PrimitiveValue::U16((0..n).map(|k| value(k) as u16).collect()),
            _ => PrimitiveValue::U32((0..n).map(value).collect()),
        };
        let vr = if self.bits.0 == 8 {
            VR::OB
        } else if self.bits.0 == 16 {
            VR::OW
        } else {
            VR::OL
        };
        put(&mut o, tags::PIXEL_DATA, vr, pixels);
        o
    }

    fn bytes(&self) -> Vec<u8> {
        dicom_bytes(self.build_frames(1), self.ts)
    }
}

fn dicom_bytes(obj: InMemDicomObject, ts: &str) -> Vec<u8> {
    via_file("x.dcm", |p| {
        dicom::write(obj, ts, p);
    })
}

/// Two frames with shared orientation and spacing and per-frame positions and rescale.
fn enhanced_multiframe() -> Vec<u8> {
    let sl = Slice::new("7.7", 0, [0.0; 3]);
    let mut o = sl.build_frames(2);
    let frames: Vec<([f64; 3], f64)> = (0..2)
        .map(|f| ([-2.0 * f as f64, 4.0, 5.0], f as f64 * 10.0))
        .collect();
    dicom::make_enhanced(&mut o, [0.0, 1.0, 0.0, 0.0, 0.0, -1.0], [0.6, 0.8], &frames);
    dicom_bytes(o, sl.ts)
}
