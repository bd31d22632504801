//! NIfTI and DICOM readers against tiny fixtures written here: NIfTI headers byte by byte (so
//! every field is under the test's control), DICOM files through dicom-object's in-memory API.

use std::cell::RefCell;
use std::path::{Path, PathBuf};

use dicom_core::value::{PixelFragmentSequence, PrimitiveValue, Value};
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use drr::geometry::Vec3;
use drr::io::{Progress, Quiet, ReadError, read_volume};
use drr::volume::{Units, Volume};

fn close(a: Vec3, b: Vec3, tol: f64) -> bool {
    a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= tol)
}

#[track_caller]
fn assert_close(a: Vec3, b: Vec3) {
    assert!(close(a, b, 1e-4), "{a:?} != {b:?}");
}

#[track_caller]
fn assert_err(r: Result<Volume, ReadError>, needles: &[&str]) -> String {
    let e = match r {
        Ok(v) => panic!("expected an error, got a volume of {:?}", v.dims),
        Err(e) => e.to_string(),
    };
    for n in needles {
        assert!(e.contains(n), "error {e:?} does not mention {n:?}");
    }
    e
}

/// Records progress calls.
#[derive(Default)]
struct Recorder {
    events: RefCell<Vec<(String, u64)>>,
}
impl Progress for Recorder {
    fn start(&self, what: &str, total: u64) {
        self.events
            .borrow_mut()
            .push((format!("start {what}"), total));
    }
    fn advance(&self, done: u64) {
        self.events.borrow_mut().push(("advance".into(), done));
    }
    fn finish(&self) {
        self.events.borrow_mut().push(("finish".into(), 0));
    }
}

// ---------------------------------------------------------------------------------------------
// NIfTI

use crate::common::compress::gzip;
use crate::common::dicom::{self, ds, put};
use crate::common::nifti::Nii;

impl Nii {
    fn write(&self, dir: &Path, name: &str, data: &[u8]) -> PathBuf {
        let path = dir.join(name);
        let bytes = self.bytes(data);
        let gz = name.ends_with(".gz");
        std::fs::write(&path, if gz { gzip(&bytes) } else { bytes }).unwrap();
        path
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// RAS affine rows applied to an index, then to LPS by negating x and y.
fn lps_from_ras(srow: &[[f64; 4]; 3], ijk: [f64; 3]) -> Vec3 {
    let ras: Vec<f64> = srow
        .iter()
        .map(|r| r[0] * ijk[0] + r[1] * ijk[1] + r[2] * ijk[2] + r[3])
        .collect();
    [-ras[0], -ras[1], ras[2]]
}

#[test]
fn nifti_float32_sform_values_and_order() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [3, 2, 2];
    let values: Vec<f32> = (0..12).map(|v| v as f32 * 1.5 - 3.0).collect();
    let mut h = Nii::new(dims, 16, 32);
    h.sform_code = 1;
    h.srow = [
        [0.5, 0.0, 0.0, 10.0],
        [0.0, 0.75, 0.0, -20.0],
        [0.0, 0.0, 2.0, 30.0],
    ];
    let path = h.write(dir.path(), "f.nii", &f32_bytes(&values));
    let rec = Recorder::default();
    let v = read_volume(&path, &rec).unwrap();
    assert_eq!(v.dims, [3, 2, 2]);
    assert_eq!(v.units, Units::Hounsfield);
    assert_eq!(
        v.data.as_slice(),
        values.as_slice(),
        "x fastest, as in the file"
    );
    assert_eq!(v.spacing_mm, [0.5, 0.75, 2.0]);
    assert_close(v.origin_mm, [-10.0, 20.0, 30.0]);
    assert_eq!(
        v.direction,
        [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
    );
    assert_close(
        v.world_from_index().apply([2.0, 1.0, 1.0]),
        [-11.0, 19.25, 32.0],
    );

    let events = rec.events.borrow();
    assert_eq!(events[0].0, "start reading f.nii");
    let total = events[0].1;
    assert_eq!(total, std::fs::metadata(&path).unwrap().len());
    let last_advance = events.iter().rev().find(|e| e.0 == "advance").unwrap().1;
    assert_eq!(last_advance, total, "every byte reported");
    assert_eq!(events.last().unwrap().0, "finish");
}

#[test]
fn nifti_int16_with_slope_and_intercept() {
    let dir = tempfile::tempdir().unwrap();
    let raw: [i16; 8] = [-2, -1, 0, 1, 2, 100, -100, 32767];
    let bytes: Vec<u8> = raw.iter().flat_map(|x| x.to_le_bytes()).collect();
    let mut h = Nii::new([2, 2, 2], 4, 16);
    h.scl_slope = 0.5;
    h.scl_inter = -1024.0;
    let v = read_volume(&h.write(dir.path(), "s.nii", &bytes), &Quiet).unwrap();
    let want: Vec<f32> = raw.iter().map(|&x| x as f32 * 0.5 - 1024.0).collect();
    assert_eq!(v.data.as_slice(), want.as_slice());

    // Slope 0 means no scaling (the intercept is ignored too).
    h.scl_slope = 0.0;
    let v = read_volume(&h.write(dir.path(), "u.nii", &bytes), &Quiet).unwrap();
    let want: Vec<f32> = raw.iter().map(|&x| x as f32).collect();
    assert_eq!(v.data.as_slice(), want.as_slice());
}

#[test]
fn nifti_every_supported_datatype() {
    let dir = tempfile::tempdir().unwrap();
    let vals = [0.0f64, 1.0, 7.0, 100.0];
    let signed = [-100.0f64, -1.0, 0.0, 120.0];
    type Enc = fn(f64) -> Vec<u8>;
    let cases: [(i16, i16, &[f64; 4], Enc); 8] = [
        (2, 8, &vals, |v| vec![v as u8]),
        (256, 8, &signed, |v| (v as i8).to_le_bytes().to_vec()),
        (4, 16, &signed, |v| (v as i16).to_le_bytes().to_vec()),
        (512, 16, &vals, |v| {
            ((v as u16) + 60000).to_le_bytes().to_vec()
        }),
        (8, 32, &signed, |v| {
            ((v as i32) * 100000).to_le_bytes().to_vec()
        }),
        (768, 32, &vals, |v| {
            ((v as u32) + 4_000_000_000).to_le_bytes().to_vec()
        }),
        (16, 32, &signed, |v| {
            (v as f32 + 0.25).to_le_bytes().to_vec()
        }),
        (64, 64, &signed, |v| (v + 0.125).to_le_bytes().to_vec()),
    ];
    for (code, bitpix, input, enc) in cases {
        let bytes: Vec<u8> = input.iter().flat_map(|&v| enc(v)).collect();
        let h = Nii::new([2, 2, 1], code, bitpix);
        let v = read_volume(
            &h.write(dir.path(), &format!("t{code}.nii"), &bytes),
            &Quiet,
        )
        .unwrap_or_else(|e| panic!("datatype {code}: {e}"));
        let want: Vec<f32> = input
            .iter()
            .map(|&x| match code {
                512 => (x + 60000.0) as f32,
                8 => (x * 100000.0) as f32,
                768 => (x + 4.0e9) as f32,
                16 => (x + 0.25) as f32,
                64 => (x + 0.125) as f32,
                _ => x as f32,
            })
            .collect();
        assert_eq!(v.data.as_slice(), want.as_slice(), "datatype {code}");
    }
}

#[test]
fn nifti_qform_with_qfac_minus_one() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = Nii::new([2, 3, 4], 16, 32);
    // 90 degrees about z: a = d = sqrt(1/2), so R = [[0,-1,0],[1,0,0],[0,0,1]].
    let s = std::f32::consts::FRAC_1_SQRT_2;
    h.qform_code = 1;
    h.quatern = [0.0, 0.0, s];
    h.qoffset = [10.0, 20.0, 30.0];
    h.pixdim = [-1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0];
    let path = h.write(dir.path(), "q.nii", &f32_bytes(&[0.0; 24]));
    let v = read_volume(&path, &Quiet).unwrap();
    // RAS = R diag(2, 3, -4) [i j k] + t = (-3j + 10, 2i + 20, -4k + 30).
    let ras = [
        [0.0, -3.0, 0.0, 10.0],
        [2.0, 0.0, 0.0, 20.0],
        [0.0, 0.0, -4.0, 30.0],
    ];
    for ijk in [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [1.0, 0.0, 2.0]] {
        assert_close(v.world_from_index().apply(ijk), lps_from_ras(&ras, ijk));
    }
    assert_eq!(
        v.spacing_mm.map(|s| (s * 1e6).round() / 1e6),
        [2.0, 3.0, 4.0]
    );
    // RAS->LPS keeps handedness; qfac = -1 makes the index grid left-handed.
    assert!((v.world_from_index().determinant() + 24.0).abs() < 1e-4);
}

#[test]
fn nifti_pixdim_only_in_metres() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = Nii::new([2, 2, 2], 16, 32);
    h.pixdim = [1.0, 0.0015, 0.002, 0.0025, 0.0, 0.0, 0.0, 0.0];
    h.xyzt_units = 1 | 8; // metres, seconds
    let v = read_volume(&h.write(dir.path(), "p.nii", &f32_bytes(&[0.0; 8])), &Quiet).unwrap();
    let s = v.spacing_mm.map(|s| (s * 1e6).round() / 1e6);
    assert_eq!(s, [1.5, 2.0, 2.5]);
    assert_close(v.origin_mm, [0.0; 3]);
    assert_close(
        v.world_from_index().apply([1.0, 1.0, 1.0]),
        [-1.5, -2.0, 2.5],
    );

    h.xyzt_units = 3; // micrometres
    h.pixdim = [1.0, 500.0, 500.0, 1000.0, 0.0, 0.0, 0.0, 0.0];
    let v = read_volume(&h.write(dir.path(), "u.nii", &f32_bytes(&[0.0; 8])), &Quiet).unwrap();
    assert_eq!(
        v.spacing_mm.map(|s| (s * 1e6).round() / 1e6),
        [0.5, 0.5, 1.0]
    );
}

#[test]
fn nifti_flipped_sheared_sform_places_every_voxel() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [3, 4, 2];
    let values: Vec<f32> = (0..24).map(|v| v as f32).collect();
    let mut h = Nii::new(dims, 16, 32);
    h.sform_code = 2;
    // x flipped, y and z axes swapped with z flipped, plus a shear: far from identity.
    let srow = [
        [-2.0, 0.0, 0.0, 50.0],
        [0.0, 0.0, 3.0, -20.0],
        [0.0, -1.5, 0.5, 10.0],
    ];
    h.srow = srow.map(|r| r.map(|v| v as f32));
    // A qform that disagrees: the sform must win.
    h.qform_code = 1;
    h.qoffset = [999.0, 999.0, 999.0];
    let v = read_volume(
        &h.write(dir.path(), "flip.nii", &f32_bytes(&values)),
        &Quiet,
    )
    .unwrap();
    for (i, j, k) in [
        (0, 0, 0),
        (2, 0, 0),
        (0, 3, 0),
        (0, 0, 1),
        (2, 3, 1),
        (1, 2, 1),
    ] {
        let ijk = [i as f64, j as f64, k as f64];
        assert_close(v.world_from_index().apply(ijk), lps_from_ras(&srow, ijk));
        assert_eq!(v.at(i, j, k), (i + 3 * (j + 4 * k)) as f32);
    }
}

#[test]
fn nifti_gz_and_4d_single_volume() {
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<f32> = (0..8).map(|v| v as f32).collect();
    let mut h = Nii::new([2, 2, 2], 16, 32);
    h.pixdim[1] = 0.8;
    let plain = read_volume(&h.write(dir.path(), "a.nii", &f32_bytes(&values)), &Quiet).unwrap();
    let gz = read_volume(
        &h.write(dir.path(), "a.nii.gz", &f32_bytes(&values)),
        &Quiet,
    )
    .unwrap();
    assert_eq!(gz.data, plain.data);
    assert_eq!(gz.spacing_mm, plain.spacing_mm);
    assert_eq!(gz.spacing_mm[0], 0.800000011920929);

    h.dim[0] = 4;
    h.dim[4] = 1;
    let v = read_volume(
        &h.write(dir.path(), "t.nii.gz", &f32_bytes(&values)),
        &Quiet,
    )
    .unwrap();
    assert_eq!(v.dims, [2, 2, 2]);
    assert_eq!(v.data, plain.data);
}

#[test]
fn nifti_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let h = Nii::new([2, 2, 2], 1024, 64);
    let e = assert_err(
        read_volume(&h.write(d, "i64.nii", &[0; 64]), &Quiet),
        &["i64.nii", "datatype", "1024", "int64"],
    );
    assert!(e.contains("not supported"));

    let mut h = Nii::new([2, 2, 2], 16, 32);
    h.dim[0] = 4;
    h.dim[4] = 2;
    assert_err(
        read_volume(&h.write(d, "two.nii", &[0; 64]), &Quiet),
        &["two.nii", "dim", "2 volumes"],
    );

    let h = Nii::new([2, 2, 2], 16, 32);
    assert_err(
        read_volume(&h.write(d, "short.nii", &[0; 20]), &Quiet),
        &["short.nii", "truncated", "20 of 32 bytes"],
    );
    assert_err(
        read_volume(&h.write(d, "short.nii.gz", &[0; 20]), &Quiet),
        &["short.nii.gz", "truncated"],
    );
    std::fs::write(d.join("hdr.nii"), &h.bytes(&[])[..200]).unwrap();
    assert_err(
        read_volume(&d.join("hdr.nii"), &Quiet),
        &["hdr.nii", "header", "200 of 348"],
    );
    let mut bad = h.bytes(&[0; 32]);
    bad[344..348].copy_from_slice(b"xyz\0");
    std::fs::write(d.join("magic.nii"), bad).unwrap();
    assert_err(
        read_volume(&d.join("magic.nii"), &Quiet),
        &["magic.nii", "magic"],
    );

    let mut h = Nii::new([2, 2, 2], 16, 32);
    h.pixdim[2] = 0.0;
    assert_err(
        read_volume(&h.write(d, "zero.nii", &[0; 32]), &Quiet),
        &["zero.nii", "pixdim[2]", "0"],
    );
    let mut h = Nii::new([2, 2, 2], 16, 32);
    h.sform_code = 1;
    h.srow = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];
    assert_err(
        read_volume(&h.write(d, "sing.nii", &[0; 32]), &Quiet),
        &["sing.nii", "sform", "axis 1"],
    );
    let h = Nii::new([2, 2, 2], 16, 32);
    let nan = f32_bytes(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_err(
        read_volume(&h.write(d, "nan.nii", &nan), &Quiet),
        &["nan.nii", "data", "(0, 1, 0)"],
    );
}

// ---------------------------------------------------------------------------------------------
// DICOM

const EXPLICIT_LE: &str = uids::EXPLICIT_VR_LITTLE_ENDIAN;
const IMPLICIT_LE: &str = uids::IMPLICIT_VR_LITTLE_ENDIAN;
const EXPLICIT_BE: &str = "1.2.840.10008.1.2.2";

/// One CT slice; tests change fields, or remove tags from `build()`'s result.
#[derive(Clone)]
struct Slice {
    series: String,
    instance: usize,
    rows: u16,
    cols: u16,
    position: Vec3,
    orientation: [f64; 6],
    /// [row spacing, column spacing].
    spacing: [f64; 2],
    slope: f64,
    intercept: f64,
    bits_allocated: u16,
    bits_stored: u16,
    signed: bool,
    /// Stored container values (bit patterns), row-major, column index fastest.
    pixels: Vec<u32>,
    ts: &'static str,
}

impl Slice {
    fn new(series: &str, instance: usize, position: Vec3, pixels: Vec<u32>) -> Slice {
        Slice {
            series: series.into(),
            instance,
            rows: 4,
            cols: 6,
            position,
            orientation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            spacing: [1.0, 1.0],
            slope: 1.0,
            intercept: 0.0,
            bits_allocated: 16,
            bits_stored: 16,
            signed: false,
            pixels,
            ts: EXPLICIT_LE,
        }
    }

    fn build(&self) -> InMemDicomObject {
        let mut o = InMemDicomObject::new_empty();
        let uid = format!("2.25.{}{}", self.series.len(), self.instance + 1000);
        put(&mut o, tags::SOP_CLASS_UID, VR::UI, uids::CT_IMAGE_STORAGE);
        put(&mut o, tags::SOP_INSTANCE_UID, VR::UI, uid);
        put(&mut o, tags::MODALITY, VR::CS, "CT");
        put(
            &mut o,
            tags::SERIES_INSTANCE_UID,
            VR::UI,
            self.series.as_str(),
        );
        let description = format!("desc {}", self.series);
        put(&mut o, tags::SERIES_DESCRIPTION, VR::LO, description);
        put(
            &mut o,
            tags::INSTANCE_NUMBER,
            VR::IS,
            self.instance.to_string(),
        );
        put(&mut o, tags::SLICE_THICKNESS, VR::DS, "2.5");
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
        put(&mut o, tags::ROWS, VR::US, self.rows);
        put(&mut o, tags::COLUMNS, VR::US, self.cols);
        put(&mut o, tags::PIXEL_SPACING, VR::DS, ds(&self.spacing));
        put(&mut o, tags::BITS_ALLOCATED, VR::US, self.bits_allocated);
        put(&mut o, tags::BITS_STORED, VR::US, self.bits_stored);
        put(&mut o, tags::HIGH_BIT, VR::US, self.bits_stored - 1);
        put(
            &mut o,
            tags::PIXEL_REPRESENTATION,
            VR::US,
            self.signed as u16,
        );
        put(
            &mut o,
            tags::RESCALE_INTERCEPT,
            VR::DS,
            ds(&[self.intercept]),
        );
        put(&mut o, tags::RESCALE_SLOPE, VR::DS, ds(&[self.slope]));
        let pixels = &self.pixels;
        match self.bits_allocated {
            8 => put(
                &mut o,
                tags::PIXEL_DATA,
                VR::OB,
                PrimitiveValue::U8(pixels.iter().map(|&p| p as u8).collect()),
            ),
            16 => put(
                &mut o,
                tags::PIXEL_DATA,
                VR::OW,
                PrimitiveValue::U16(pixels.iter().map(|&p| p as u16).collect()),
            ),
            _ => put(
                &mut o,
                tags::PIXEL_DATA,
                VR::OB,
                PrimitiveValue::U8(pixels.iter().flat_map(|p| p.to_le_bytes()).collect()),
            ),
        }
        o
    }

    fn write(&self, dir: &Path, name: &str) -> PathBuf {
        dicom::write(self.build(), self.ts, &dir.join(name))
    }
}

fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn mul(a: Vec3, s: f64) -> Vec3 {
    a.map(|v| v * s)
}

/// Stored value of pixel (column i, row j) of slice k, 0..=545.
fn stored(i: usize, j: usize, k: usize) -> u32 {
    (k * 100 + j * 10 + i) as u32
}

fn pixels(k: usize) -> Vec<u32> {
    (0..4)
        .flat_map(|j| (0..6).map(move |i| stored(i, j, k)))
        .collect()
}

#[test]
fn dicom_oblique_series_shuffled_with_rescale() {
    let dir = tempfile::tempdir().unwrap();
    // Row direction (0.8, 0.6, 0), column direction (0, 0, -1): normal (-0.6, 0.8, 0).
    let row = [0.8, 0.6, 0.0];
    let col = [0.0, 0.0, -1.0];
    let normal = [-0.6, 0.8, 0.0];
    let p0 = [-12.5, 40.0, 7.25];
    // File names deliberately out of position order.
    let names = ["c.dcm", "e.dcm", "a.dcm", "d.dcm", "b.dcm"];
    for (k, name) in names.iter().enumerate() {
        let mut s = Slice::new(
            "1.2.3.4",
            10 - k,
            add(p0, mul(normal, 2.5 * k as f64)),
            pixels(k),
        );
        s.orientation = [row[0], row[1], row[2], col[0], col[1], col[2]];
        s.spacing = [0.7, 1.3];
        s.slope = 1.0 + 0.5 * k as f64;
        s.intercept = -1024.0 + k as f64;
        s.write(dir.path(), name);
    }
    let rec = Recorder::default();
    let v = read_volume(dir.path(), &rec).unwrap();
    assert_eq!(v.dims, [6, 4, 5]);
    assert_eq!(v.units, Units::Hounsfield);
    assert_close(v.spacing_mm, [1.3, 0.7, 2.5]);
    assert_close(v.origin_mm, p0);
    for c in 0..3 {
        assert_close(
            [v.direction[0][c], v.direction[1][c], v.direction[2][c]],
            [row, col, normal][c],
        );
    }
    for (i, j, k) in [(0, 0, 0), (5, 0, 0), (0, 3, 0), (5, 3, 4), (2, 1, 3)] {
        let want = add(
            add(add(p0, mul(row, 1.3 * i as f64)), mul(col, 0.7 * j as f64)),
            mul(normal, 2.5 * k as f64),
        );
        assert_close(
            v.world_from_index().apply([i as f64, j as f64, k as f64]),
            want,
        );
        let hu = stored(i, j, k) as f64 * (1.0 + 0.5 * k as f64) - 1024.0 + k as f64;
        assert_eq!(v.at(i, j, k), hu as f32, "voxel ({i}, {j}, {k})");
    }
    let events = rec.events.borrow();
    assert!(events.contains(&("start reading DICOM headers".into(), 5)));
    assert!(events.contains(&("start reading DICOM slices".into(), 5)));
    assert!(events.contains(&("advance".into(), 5)));
}

#[test]
fn dicom_pixel_formats_and_transfer_syntaxes() {
    // (bits allocated, bits stored, signed, stored pattern, expected value)
    let cases: [(u16, u16, bool, u32, f64); 7] = [
        (16, 16, true, (-1234i16) as u16 as u32, -1234.0),
        (16, 16, false, 60000, 60000.0),
        // 12 bits stored, garbage above bit 11: masked, then sign-extended from bit 11.
        (16, 12, true, 0xAFFB, -5.0),
        (16, 12, false, 0xAFFB, 4091.0),
        (8, 8, false, 200, 200.0),
        (32, 32, true, (-70000i32) as u32, -70000.0),
        (32, 32, false, 3_000_000_000, 3.0e9),
    ];
    for ts in [EXPLICIT_LE, IMPLICIT_LE, EXPLICIT_BE] {
        for (n, &(bits, stored_bits, signed, pattern, want)) in cases.iter().enumerate() {
            if ts == EXPLICIT_BE && bits != 16 {
                continue; // OB data has no byte order to test
            }
            let dir = tempfile::tempdir().unwrap();
            for k in 0..2 {
                let mut px = vec![0u32; 24];
                px[7] = pattern;
                let mut s = Slice::new("9.9", k, [0.0, 0.0, 3.0 * k as f64], px);
                s.bits_allocated = bits;
                s.bits_stored = stored_bits;
                s.signed = signed;
                s.ts = ts;
                s.slope = 2.0;
                s.intercept = -3.0;
                s.write(dir.path(), &format!("{k}.dcm"));
            }
            let v = read_volume(dir.path(), &Quiet)
                .unwrap_or_else(|e| panic!("case {n} with {ts}: {e}"));
            assert_eq!(
                v.at(1, 1, 1) as f64,
                (want * 2.0 - 3.0) as f32 as f64,
                "case {n} with {ts}"
            );
            assert_eq!(v.at(0, 0, 0), -3.0);
        }
    }
}

#[test]
fn dicom_gantry_tilt_is_a_sheared_grid() {
    let dir = tempfile::tempdir().unwrap();
    // Axial slices whose positions step 2 mm in z and 0.6 mm in y: a tilted gantry.
    let step = [0.0, 0.6, 2.0];
    let p0 = [-3.0, -5.0, 100.0];
    for k in 0..4 {
        let mut s = Slice::new("7.7", k, add(p0, mul(step, k as f64)), pixels(k));
        s.spacing = [0.5, 0.9];
        s.write(dir.path(), &format!("{}.dcm", 3 - k));
    }
    let v = read_volume(dir.path(), &Quiet).unwrap();
    let len = (0.36f64 + 4.0).sqrt();
    assert_close(v.spacing_mm, [0.9, 0.5, len]);
    assert_close(
        [v.direction[0][2], v.direction[1][2], v.direction[2][2]],
        mul(step, 1.0 / len),
    );
    for (i, j, k) in [(0, 0, 0), (5, 3, 3), (1, 2, 2), (4, 0, 1)] {
        // DICOM: each slice's pixel (i, j) is at its own IPP + i * 0.9 x + j * 0.5 y.
        let ipp = add(p0, mul(step, k as f64));
        let want = add(ipp, [0.9 * i as f64, 0.5 * j as f64, 0.0]);
        assert_close(
            v.world_from_index().apply([i as f64, j as f64, k as f64]),
            want,
        );
        assert_eq!(v.at(i, j, k), stored(i, j, k) as f32);
    }
}

#[test]
fn dicom_single_file_and_multiframe() {
    let dir = tempfile::tempdir().unwrap();
    // One slice as a file: its thickness is the third spacing.
    let path = Slice::new("5.5", 1, [1.0, 2.0, 3.0], pixels(0)).write(dir.path(), "one.dcm");
    let v = read_volume(&path, &Quiet).unwrap();
    assert_eq!(v.dims, [6, 4, 1]);
    assert_close(v.spacing_mm, [1.0, 1.0, 2.5]);
    assert_close(v.origin_mm, [1.0, 2.0, 3.0]);
    assert_eq!(v.at(5, 3, 0), stored(5, 3, 0) as f32);

    // An enhanced multi-frame file: shared orientation and spacing, per-frame positions and
    // rescale, frames stored in descending position order.
    let mut o = Slice::new("6.6", 1, [0.0; 3], vec![]).build();
    // Normal of row (0,1,0) x column (0,0,-1) is (-1, 0, 0): frame f at x = -2f, stored reversed.
    let frames: Vec<([f64; 3], f64)> = (0..3)
        .map(|f| ([-2.0 * (2 - f) as f64, 4.0, 5.0], f as f64 * 10.0))
        .collect();
    dicom::make_enhanced(&mut o, [0.0, 1.0, 0.0, 0.0, 0.0, -1.0], [0.6, 0.8], &frames);
    let px: Vec<u16> = (0..3)
        .flat_map(|f| pixels(f).into_iter().map(|p| p as u16))
        .collect();
    put(
        &mut o,
        tags::PIXEL_DATA,
        VR::OW,
        PrimitiveValue::U16(px.into()),
    );
    let path = dicom::write(o, EXPLICIT_LE, &dir.path().join("multi.dcm"));
    let v = read_volume(&path, &Quiet).unwrap();
    assert_eq!(v.dims, [6, 4, 3]);
    assert_close(v.spacing_mm, [0.8, 0.6, 2.0]);
    assert_close(v.origin_mm, [0.0, 4.0, 5.0]);
    assert_close(
        v.world_from_index().apply([1.0, 1.0, 2.0]),
        [-4.0, 4.8, 4.4],
    );
    // Slice k = 0 is the last frame stored (f = 2, intercept 20).
    assert_eq!(v.at(3, 2, 0), stored(3, 2, 2) as f32 + 20.0);
    assert_eq!(v.at(3, 2, 2), stored(3, 2, 0) as f32);
}

/// A valid 3-slice series in `dir`, axial, 2 mm apart.
fn series(dir: &Path, uid: &str, prefix: &str, n: usize) {
    for k in 0..n {
        Slice::new(uid, k, [0.0, 0.0, 2.0 * k as f64], pixels(k))
            .write(dir, &format!("{prefix}{k}.dcm"));
    }
}

#[test]
fn dicom_skips_junk_files() {
    let dir = tempfile::tempdir().unwrap();
    series(dir.path(), "1.1", "s", 3);
    std::fs::write(dir.path().join("README.txt"), "not an image").unwrap();
    std::fs::write(dir.path().join("zero"), []).unwrap();
    std::fs::create_dir(dir.path().join("subdir")).unwrap();
    // A DICOM object without an image (say a structured report) is skipped too.
    let mut sr = InMemDicomObject::new_empty();
    put(&mut sr, tags::SERIES_INSTANCE_UID, VR::UI, "3.3");
    dicom::write(sr, EXPLICIT_LE, &dir.path().join("sr.dcm"));
    let v = read_volume(dir.path(), &Quiet).unwrap();
    assert_eq!(v.dims, [6, 4, 3]);
}

#[test]
fn dicom_series_errors() {
    // Empty directory, and one with junk only.
    let dir = tempfile::tempdir().unwrap();
    assert_err(read_volume(dir.path(), &Quiet), &["empty directory"]);
    std::fs::write(dir.path().join("junk.bin"), [1u8; 300]).unwrap();
    assert_err(
        read_volume(dir.path(), &Quiet),
        &["no DICOM image files", "1 not DICOM"],
    );

    // A missing slice: positions 0, 2, 6, 8 mm.
    let dir = tempfile::tempdir().unwrap();
    for (k, z) in [0.0, 2.0, 6.0, 8.0].iter().enumerate() {
        Slice::new("1.1", k, [0.0, 0.0, *z], pixels(k)).write(dir.path(), &format!("{k}.dcm"));
    }
    assert_err(
        read_volume(dir.path(), &Quiet),
        &[
            "ImagePositionPatient",
            "gap",
            "1 missing",
            "[0.0, 0.0, 2.0]",
            "[0.0, 0.0, 6.0]",
            "2.dcm",
        ],
    );

    // Uneven spacing, and a duplicate position.
    let dir = tempfile::tempdir().unwrap();
    for (k, z) in [0.0, 2.0, 4.0, 5.2, 7.2].iter().enumerate() {
        Slice::new("1.1", k, [0.0, 0.0, *z], pixels(k)).write(dir.path(), &format!("{k}.dcm"));
    }
    assert_err(
        read_volume(dir.path(), &Quiet),
        &["uneven spacing", "1.2000 mm"],
    );
    let dir = tempfile::tempdir().unwrap();
    for (k, z) in [0.0, 2.0, 2.0, 4.0].iter().enumerate() {
        Slice::new("1.1", k, [0.0, 0.0, *z], pixels(k)).write(dir.path(), &format!("{k}.dcm"));
    }
    assert_err(
        read_volume(dir.path(), &Quiet),
        &["duplicate slice position", "1.dcm", "2.dcm"],
    );

    // Two series in one directory.
    let dir = tempfile::tempdir().unwrap();
    series(dir.path(), "1.2.3", "a", 3);
    series(dir.path(), "4.5.6", "b", 2);
    assert_err(
        read_volume(dir.path(), &Quiet),
        &[
            "SeriesInstanceUID",
            "2 image series",
            "1.2.3 (\"desc 1.2.3\", CT, 3 slices)",
            "4.5.6 (\"desc 4.5.6\", CT, 2 slices)",
        ],
    );

    // A missing required tag, naming the file.
    for tag in [
        tags::IMAGE_POSITION_PATIENT,
        tags::PIXEL_SPACING,
        tags::ROWS,
        tags::BITS_ALLOCATED,
        tags::SERIES_INSTANCE_UID,
    ] {
        let dir = tempfile::tempdir().unwrap();
        series(dir.path(), "1.1", "s", 2);
        let mut o = Slice::new("1.1", 9, [0.0, 0.0, 4.0], pixels(2)).build();
        o.remove_element(tag);
        dicom::write(o, EXPLICIT_LE, &dir.path().join("bad.dcm"));
        let r = read_volume(dir.path(), &Quiet);
        if tag == tags::ROWS {
            // Without Rows the file is no image: skipped, and the rest still reads.
            assert_eq!(r.unwrap().dims, [6, 4, 2]);
        } else {
            assert_err(r, &["bad.dcm", "missing", &tag.to_string()]);
        }
    }
}

#[test]
fn dicom_content_errors() {
    let write_one = |edit: &dyn Fn(&mut Slice, &mut InMemDicomObject)| {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Slice::new("1.1", 0, [0.0; 3], pixels(0));
        let mut o = s.build();
        edit(&mut s, &mut o);
        let path = dicom::write(o, s.ts, &dir.path().join("x.dcm"));
        (dir, read_volume(&path, &Quiet))
    };
    let (_d, r) = write_one(&|_, o| put(o, tags::MODALITY, VR::CS, "MR"));
    assert_err(r, &["x.dcm", "Modality", "MR", "only CT"]);
    let (_d, r) = write_one(&|_, o| put(o, tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "RGB"));
    assert_err(r, &["x.dcm", "PhotometricInterpretation", "RGB"]);
    let (_d, r) = write_one(&|_, o| put(o, tags::SAMPLES_PER_PIXEL, VR::US, 3u16));
    assert_err(r, &["x.dcm", "SamplesPerPixel", "3"]);
    let (_d, r) = write_one(&|_, o| {
        put(
            o,
            tags::PIXEL_DATA,
            VR::OW,
            PrimitiveValue::U16(vec![0u16; 20].into()),
        )
    });
    assert_err(
        r,
        &["x.dcm", "PixelData", "truncated", "40 bytes, expected 48"],
    );
    let (_d, r) = write_one(&|_, o| put(o, tags::PIXEL_SPACING, VR::DS, "0\\1"));
    assert_err(r, &["x.dcm", "PixelSpacing", "positive"]);
    let (_d, r) = write_one(&|_, o| put(o, tags::BITS_ALLOCATED, VR::US, 12u16));
    assert_err(r, &["x.dcm", "BitsAllocated", "12"]);
    let (_d, r) = write_one(&|_, o| {
        put(
            o,
            tags::IMAGE_ORIENTATION_PATIENT,
            VR::DS,
            "1\\0\\0\\1\\0\\0",
        )
    });
    assert_err(r, &["x.dcm", "ImageOrientationPatient", "orthogonal"]);
    let (_d, r) = write_one(&|_, o| put(o, tags::IMAGE_POSITION_PATIENT, VR::DS, "1\\2"));
    assert_err(r, &["x.dcm", "ImagePositionPatient", "expected 3"]);

    // A compressed transfer syntax is refused by name.
    let (_d, r) = write_one(&|s, o| {
        s.ts = uids::JPEG_BASELINE8_BIT;
        o.put(DataElement::new(
            tags::PIXEL_DATA,
            VR::OB,
            Value::PixelSequence(PixelFragmentSequence::new(
                vec![],
                vec![vec![0xFFu8, 0xD8, 0xFF, 0xD9]],
            )),
        ));
    });
    assert_err(
        r,
        &[
            "x.dcm",
            "TransferSyntaxUID",
            "1.2.840.10008.1.2.4.50",
            "JPEG Baseline",
        ],
    );

    // Mismatched pixel spacing inside a series.
    let dir = tempfile::tempdir().unwrap();
    series(dir.path(), "1.1", "s", 2);
    let mut s = Slice::new("1.1", 5, [0.0, 0.0, 4.0], pixels(2));
    s.spacing = [1.0, 1.1];
    s.write(dir.path(), "odd.dcm");
    assert_err(
        read_volume(dir.path(), &Quiet),
        &["odd.dcm", "PixelSpacing", "differs"],
    );

    // A lone non-DICOM file named .dcm.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("fake.dcm"), b"hello").unwrap();
    assert_err(
        read_volume(&dir.path().join("fake.dcm"), &Quiet),
        &["fake.dcm", "not a DICOM file"],
    );
}
