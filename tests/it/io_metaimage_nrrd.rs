//! MetaImage and NRRD: round trips through drr's writers, fixture files written byte by byte
//! the way ITK, 3D Slicer, plastimatch and teem write them, and every error the readers
//! promise (each must name the file and the field or value at fault).

use std::cell::RefCell;
use std::path::{Path, PathBuf};

use drr::io::{Progress, Quiet, metaimage, nrrd, read_volume};
use drr::{Units, Volume};

use crate::common::compress::{gzip, zlib};
use crate::common::header::{edited, mha_text, shorts};

// ---------------------------------------------------------------------------------------------
// Helpers

fn put(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).unwrap();
    }
    std::fs::write(&p, bytes).unwrap();
    p
}

fn read(path: &Path) -> Volume {
    read_volume(path, &Quiet).unwrap_or_else(|e| panic!("{e}"))
}

/// Reads `path` expecting an error that names the file and contains every needle.
fn read_err(path: &Path, needles: &[&str]) -> String {
    let message = match read_volume(path, &Quiet) {
        Ok(_) => panic!("{} read without error", path.display()),
        Err(e) => e.to_string(),
    };
    let name = path.file_name().unwrap().to_str().unwrap();
    assert!(
        message.contains(name),
        "error does not name {name}: {message}"
    );
    for n in needles {
        assert!(message.contains(n), "error lacks `{n}`: {message}");
    }
    message
}

fn assert_close(a: [f64; 3], b: [f64; 3], tol: f64, what: &str) {
    for k in 0..3 {
        assert!(
            (a[k] - b[k]).abs() <= tol,
            "{what}: {a:?} != {b:?} (component {k})"
        );
    }
}

fn column(v: &Volume, k: usize) -> [f64; 3] {
    [v.direction[0][k], v.direction[1][k], v.direction[2][k]]
}

/// World position (mm) of voxel (i, j, k).
fn world(v: &Volume, i: usize, j: usize, k: usize) -> [f64; 3] {
    v.world_from_index().apply([i as f64, j as f64, k as f64])
}

/// The stored voxel types, with values spanning each type's range.
#[derive(Clone, Copy, Debug)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

const TYPES: [Ty; 8] = [
    Ty::I8,
    Ty::U8,
    Ty::I16,
    Ty::U16,
    Ty::I32,
    Ty::U32,
    Ty::F32,
    Ty::F64,
];

impl Ty {
    fn values(self) -> [f64; 4] {
        match self {
            Ty::I8 => [-128.0, -1.0, 0.0, 127.0],
            Ty::U8 => [0.0, 1.0, 200.0, 255.0],
            Ty::I16 => [-32768.0, -1000.0, 1.0, 32767.0],
            Ty::U16 => [0.0, 1.0, 40000.0, 65535.0],
            Ty::I32 => [-2147483648.0, -70000.0, 16777217.0, 2147483647.0],
            Ty::U32 => [0.0, 1.0, 3000000000.0, 4294967295.0],
            Ty::F32 => [-1000.5, 0.25, 3.0e38, -1.5e-10],
            Ty::F64 => [-1024.125, 1e-3, 12345.678, 1e30],
        }
    }

    fn met(self) -> &'static str {
        match self {
            Ty::I8 => "MET_CHAR",
            Ty::U8 => "MET_UCHAR",
            Ty::I16 => "MET_SHORT",
            Ty::U16 => "MET_USHORT",
            Ty::I32 => "MET_INT",
            Ty::U32 => "MET_UINT",
            Ty::F32 => "MET_FLOAT",
            Ty::F64 => "MET_DOUBLE",
        }
    }

    /// Every spelling the NRRD format allows.
    fn nrrd_spellings(self) -> &'static [&'static str] {
        match self {
            Ty::I8 => &["signed char", "int8", "int8_t"],
            Ty::U8 => &["uchar", "unsigned char", "uint8", "uint8_t"],
            Ty::I16 => &[
                "short",
                "short int",
                "signed short",
                "signed short int",
                "int16",
                "int16_t",
            ],
            Ty::U16 => &[
                "ushort",
                "unsigned short",
                "unsigned short int",
                "uint16",
                "uint16_t",
            ],
            Ty::I32 => &["int", "signed int", "int32", "int32_t"],
            Ty::U32 => &["uint", "unsigned int", "uint32", "uint32_t"],
            Ty::F32 => &["float"],
            Ty::F64 => &["double"],
        }
    }

    fn bytes(self, big: bool) -> Vec<u8> {
        let mut out = Vec::new();
        macro_rules! encode {
            ($t:ty) => {
                for v in self.values() {
                    let x = v as $t;
                    out.extend_from_slice(&if big {
                        x.to_be_bytes()
                    } else {
                        x.to_le_bytes()
                    });
                }
            };
        }
        match self {
            Ty::I8 => encode!(i8),
            Ty::U8 => encode!(u8),
            Ty::I16 => encode!(i16),
            Ty::U16 => encode!(u16),
            Ty::I32 => encode!(i32),
            Ty::U32 => encode!(u32),
            Ty::F32 => encode!(f32),
            Ty::F64 => encode!(f64),
        }
        out
    }

    /// The values as the stored type holds them, then as f32 (what drr keeps).
    fn expected(self) -> Vec<f32> {
        self.values()
            .iter()
            .map(|&v| match self {
                Ty::I8 => v as i8 as f32,
                Ty::U8 => v as u8 as f32,
                Ty::I16 => v as i16 as f32,
                Ty::U16 => v as u16 as f32,
                Ty::I32 => v as i32 as f32,
                Ty::U32 => v as u32 as f32,
                Ty::F32 => v as f32,
                Ty::F64 => v as f32,
            })
            .collect()
    }

    fn text(self) -> String {
        self.values()
            .iter()
            .map(|&v| match self {
                Ty::F32 => format!("{}", v as f32),
                Ty::F64 => format!("{v}"),
                _ => format!("{}", v as i64),
            })
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// An error case: file name, header edits, what the message must contain.
type Case<'a> = (&'a str, Vec<(&'a str, Option<&'a str>)>, Vec<&'a str>);

/// The header ITK writes for a 2x2x2 MET_SHORT volume (data: [`shorts`]), edited as
/// [`edited`] says.
fn itk_mha(edits: &[(&str, Option<&str>)]) -> String {
    let base = [
        ("ObjectType", "Image"),
        ("NDims", "3"),
        ("BinaryData", "True"),
        ("BinaryDataByteOrderMSB", "False"),
        ("CompressedData", "False"),
        ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
        ("Offset", "0 0 0"),
        ("CenterOfRotation", "0 0 0"),
        ("AnatomicalOrientation", "RAI"),
        ("ElementSpacing", "1 1 1"),
        ("DimSize", "2 2 2"),
        ("ElementType", "MET_SHORT"),
        ("ElementDataFile", "LOCAL"),
    ];
    mha_text(&edited(&base, edits))
}

/// An attached NRRD: magic, the field lines, a blank line, then `data`.
fn nrrd_file(fields: &[&str], data: &[u8]) -> Vec<u8> {
    let mut out = b"NRRD0004\n".to_vec();
    for f in fields {
        out.extend_from_slice(f.as_bytes());
        out.push(b'\n');
    }
    out.push(b'\n');
    out.extend_from_slice(data);
    out
}

/// A 2x2x2 int16 NRRD header with every required field, edited like [`itk_mha`].
fn nrrd_fields(edits: &[(&str, Option<&str>)]) -> Vec<String> {
    let base = [
        ("type", "short"),
        ("dimension", "3"),
        ("space", "left-posterior-superior"),
        ("sizes", "2 2 2"),
        ("space directions", "(1,0,0) (0,1,0) (0,0,1)"),
        ("kinds", "domain domain domain"),
        ("endian", "little"),
        ("encoding", "raw"),
        ("space origin", "(0,0,0)"),
    ];
    edited(&base, edits)
        .iter()
        .map(|(k, v)| format!("{k}: {v}"))
        .collect()
}

fn nrrd_edit(edits: &[(&str, Option<&str>)], data: &[u8]) -> Vec<u8> {
    let fields = nrrd_fields(edits);
    let refs: Vec<&str> = fields.iter().map(String::as_str).collect();
    nrrd_file(&refs, data)
}

// ---------------------------------------------------------------------------------------------
// Round trips

/// A volume with a rotated, flipped grid (det -1), anisotropic spacing and an off-grid origin.
fn oblique_volume() -> Volume {
    let (s, c) = (30f64.to_radians().sin(), 30f64.to_radians().cos());
    // Columns: i rotated 30 degrees about z, j likewise, k flipped to -z.
    let direction = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, -1.0]];
    let dims = [5, 4, 3];
    let mut data = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                data.push(x as f32 * 1.5 - y as f32 * 7.0 + z as f32 * 100.25 - 1000.0 + 0.1);
            }
        }
    }
    Volume::new(
        dims,
        [0.7, 1.3, 2.5],
        [-123.456789012345, 67.8901234567, 0.000123456789],
        direction,
        Units::Hounsfield,
        data,
    )
    .unwrap()
}

fn assert_same(a: &Volume, b: &Volume) {
    assert_eq!(a.dims, b.dims);
    for k in 0..3 {
        assert!(
            (a.spacing_mm[k] - b.spacing_mm[k]).abs() < 1e-12,
            "spacing {k}"
        );
        assert_close(column(a, k), column(b, k), 1e-9, "direction column");
    }
    assert_close(a.origin_mm, b.origin_mm, 1e-9, "origin");
    assert_eq!(a.data, b.data, "voxels");
}

#[test]
fn round_trips_keep_geometry_and_every_voxel() {
    let dir = tempfile::tempdir().unwrap();
    let v = oblique_volume();
    let cases: [(&str, bool, &str); 4] = [
        ("plain.mha", false, "CompressedData = False"),
        ("zipped.mha", true, "CompressedData = True"),
        ("plain.nrrd", false, "encoding: raw"),
        ("zipped.nrrd", true, "encoding: gzip"),
    ];
    for (name, compress, marker) in cases {
        let path = dir.path().join(name);
        if name.ends_with(".mha") {
            metaimage::write(&path, &v, compress).unwrap();
        } else {
            nrrd::write(&path, &v, compress).unwrap();
        }
        let bytes = std::fs::read(&path).unwrap();
        let head = String::from_utf8_lossy(&bytes[..600.min(bytes.len())]).into_owned();
        assert!(head.contains(marker), "{name}: {head}");
        let back = read(&path);
        assert_same(&v, &back);
        assert_eq!(back.units, Units::Hounsfield);
        // Overwriting goes through a temporary file too.
        if name.ends_with(".mha") {
            metaimage::write(&path, &v, compress).unwrap();
        } else {
            nrrd::write(&path, &v, compress).unwrap();
        }
        assert_same(&v, &read(&path));
    }
    // Only the four volumes remain: no temporary files are left behind.
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["plain.mha", "plain.nrrd", "zipped.mha", "zipped.nrrd"]
    );
}

#[test]
fn written_metaimage_follows_itk_transform_matrix_layout() {
    // ITK writes axis i's direction first: the three numbers of each axis in turn.
    let dir = tempfile::tempdir().unwrap();
    let v = Volume::new(
        [1, 1, 1],
        [1.0, 1.0, 1.0],
        [0.0; 3],
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        Units::Hounsfield,
        vec![0.0],
    )
    .unwrap();
    let path = dir.path().join("axes.mha");
    metaimage::write(&path, &v, false).unwrap();
    let text = String::from_utf8_lossy(&std::fs::read(&path).unwrap()).into_owned();
    assert!(
        text.contains("TransformMatrix = 0 1 0 -1 0 0 0 0 1\n"),
        "{text}"
    );
    assert!(text.contains("AnatomicalOrientation = ALI\n"), "{text}");
}

#[test]
fn writers_report_unwritable_paths() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no/such/dir/v.mha");
    let e = metaimage::write(&path, &oblique_volume(), false).unwrap_err();
    assert!(e.to_string().contains("v.mha"), "{e}");
    let path = dir.path().join("no/such/dir/v.nrrd");
    let e = nrrd::write(&path, &oblique_volume(), true).unwrap_err();
    assert!(e.to_string().contains("v.nrrd"), "{e}");
}

#[derive(Default)]
struct Recorder {
    calls: RefCell<Vec<(&'static str, u64)>>,
}

impl Progress for Recorder {
    fn start(&self, _what: &str, total: u64) {
        self.calls.borrow_mut().push(("start", total));
    }
    fn advance(&self, done: u64) {
        self.calls.borrow_mut().push(("advance", done));
    }
    fn finish(&self) {
        self.calls.borrow_mut().push(("finish", 0));
    }
}

#[test]
fn progress_counts_payload_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let v = oblique_volume();
    let bytes = (v.voxel_count() * 4) as u64;
    for name in ["p.mha", "p.nrrd"] {
        let path = dir.path().join(name);
        if name.ends_with(".mha") {
            metaimage::write(&path, &v, true).unwrap();
        } else {
            nrrd::write(&path, &v, false).unwrap();
        }
        let rec = Recorder::default();
        read_volume(&path, &rec).unwrap();
        let calls = rec.calls.into_inner();
        assert_eq!(calls.first(), Some(&("start", bytes)), "{calls:?}");
        assert_eq!(calls.last(), Some(&("finish", 0)), "{calls:?}");
        let advances: Vec<u64> = calls
            .iter()
            .filter(|(k, _)| *k == "advance")
            .map(|(_, d)| *d)
            .collect();
        assert_eq!(advances.last(), Some(&bytes), "{calls:?}");
        assert!(advances.windows(2).all(|w| w[0] <= w[1]));
    }
}

// ---------------------------------------------------------------------------------------------
// MetaImage fixtures

#[test]
fn metaimage_every_voxel_type_both_byte_orders_local_detached_and_zlib() {
    let dir = tempfile::tempdir().unwrap();
    for ty in TYPES {
        for big in [false, true] {
            let data = ty.bytes(big);
            let msb = if big { "True" } else { "False" };
            let tag = format!("{}_{}", ty.met(), if big { "be" } else { "le" });
            // ITK writes BinaryDataByteOrderMSB; older MetaIO files say ElementByteOrderMSB.
            let order_key = if big {
                "ElementByteOrderMSB"
            } else {
                "BinaryDataByteOrderMSB"
            };
            let fields = |data_file: &str, compressed: Option<usize>| {
                let mut f = vec![
                    ("ObjectType", "Image".to_string()),
                    ("NDims", "3".to_string()),
                    ("BinaryData", "True".to_string()),
                    (order_key, msb.to_string()),
                ];
                match compressed {
                    Some(n) => {
                        f.push(("CompressedData", "True".to_string()));
                        f.push(("CompressedDataSize", n.to_string()));
                    }
                    None => f.push(("CompressedData", "False".to_string())),
                }
                f.extend([
                    ("TransformMatrix", "1 0 0 0 1 0 0 0 1".to_string()),
                    ("Offset", "0 0 0".to_string()),
                    ("CenterOfRotation", "0 0 0".to_string()),
                    ("AnatomicalOrientation", "RAI".to_string()),
                    ("ElementSpacing", "1 1 1".to_string()),
                    ("DimSize", "2 2 1".to_string()),
                    ("ElementType", ty.met().to_string()),
                    ("ElementDataFile", data_file.to_string()),
                ]);
                let refs: Vec<(&str, &str)> = f.iter().map(|(k, v)| (*k, v.as_str())).collect();
                mha_text(&refs)
            };

            let local = [fields("LOCAL", None).into_bytes(), data.clone()].concat();
            let a = read(&put(dir.path(), &format!("{tag}.mha"), &local));

            put(dir.path(), &format!("{tag}.raw"), &data);
            let b = read(&put(
                dir.path(),
                &format!("{tag}.mhd"),
                fields(&format!("{tag}.raw"), None).as_bytes(),
            ));

            let z = zlib(&data);
            let zipped = [fields("LOCAL", Some(z.len())).into_bytes(), z].concat();
            let c = read(&put(dir.path(), &format!("{tag}_z.mha"), &zipped));

            for (what, v) in [("LOCAL", &a), ("detached", &b), ("zlib", &c)] {
                assert_eq!(v.dims, [2, 2, 1], "{tag} {what}");
                assert_eq!(*v.data, ty.expected(), "{tag} {what}");
                // x runs fastest.
                assert_eq!(v.at(1, 0, 0), ty.expected()[1], "{tag} {what}");
                assert_eq!(v.at(0, 1, 0), ty.expected()[2], "{tag} {what}");
            }
        }
    }
}

#[test]
fn metaimage_itk_header_with_rotation_lands_voxels_where_itk_does() {
    // As ITK writes it (CenterOfRotation and AnatomicalOrientation are informational). The
    // TransformMatrix is axis by axis: i runs along world +y, j along world -x, k along +z.
    let dir = tempfile::tempdir().unwrap();
    let header = mha_text(&[
        ("ObjectType", "Image"),
        ("NDims", "3"),
        ("BinaryData", "True"),
        ("BinaryDataByteOrderMSB", "False"),
        ("CompressedData", "False"),
        ("TransformMatrix", "0 1 0 -1 0 0 0 0 1"),
        ("Offset", "-10 20.5 -30"),
        ("CenterOfRotation", "0 0 0"),
        ("AnatomicalOrientation", "RAI"),
        ("ElementSpacing", "0.5 0.75 2"),
        ("DimSize", "3 2 2"),
        ("ElementType", "MET_SHORT"),
        ("ElementDataFile", "LOCAL"),
    ]);
    let values: Vec<i16> = (0..12).map(|v| v * 10 - 1000).collect();
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let v = read(&put(
        dir.path(),
        "ct.mha",
        &[header.as_bytes(), &data].concat(),
    ));
    assert_eq!(v.dims, [3, 2, 2]);
    assert_eq!(v.spacing_mm, [0.5, 0.75, 2.0]);
    assert_close(column(&v, 0), [0.0, 1.0, 0.0], 1e-12, "i");
    assert_close(column(&v, 1), [-1.0, 0.0, 0.0], 1e-12, "j");
    assert_close(column(&v, 2), [0.0, 0.0, 1.0], 1e-12, "k");
    // (2,1,1): origin + 2*0.5*(0,1,0) + 1*0.75*(-1,0,0) + 1*2*(0,0,1).
    assert_close(
        world(&v, 2, 1, 1),
        [-10.75, 21.5, -28.0],
        1e-9,
        "voxel (2,1,1)",
    );
    assert_close(
        world(&v, 0, 0, 0),
        [-10.0, 20.5, -30.0],
        1e-12,
        "voxel (0,0,0)",
    );
    assert_eq!(v.at(2, 1, 1), f32::from(values[2 + 3 * (1 + 2)]));
    assert_eq!(v.at(0, 0, 0), -1000.0);
}

#[test]
fn metaimage_crlf_header_and_aliases() {
    // A Windows-edited header with MetaIO's aliases: Position for Offset, Orientation for
    // TransformMatrix, ElementSize standing in for ElementSpacing.
    let dir = tempfile::tempdir().unwrap();
    let header = "ObjectType = Image\r\nNDims = 3\r\nDimSize = 2 1 1\r\n\
                  ElementSize = 0.25 3 4\r\nPosition = 1 2 3\r\n\
                  Orientation = -1 0 0 0 -1 0 0 0 1\r\nElementType = MET_UCHAR\r\n\
                  ElementDataFile = LOCAL\r\n";
    let v = read(&put(
        dir.path(),
        "alias.mha",
        &[header.as_bytes(), &[7, 9]].concat(),
    ));
    assert_eq!(*v.data, [7.0, 9.0]);
    assert_eq!(v.spacing_mm, [0.25, 3.0, 4.0]);
    assert_close(world(&v, 1, 0, 0), [0.75, 2.0, 3.0], 1e-12, "voxel (1,0,0)");
}

#[test]
fn metaimage_mhd_raw_pairs_with_header_size_and_subdirectory() {
    let dir = tempfile::tempdir().unwrap();
    let values = [0u16, 1, 513, 40000, 65535, 2, 3, 4];
    let be: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
    let expected: Vec<f32> = values.iter().map(|&v| f32::from(v)).collect();
    let header = |data_file: &str, header_size: &str| {
        mha_text(&[
            ("ObjectType", "Image"),
            ("NDims", "3"),
            ("BinaryData", "True"),
            ("BinaryDataByteOrderMSB", "True"),
            ("CompressedData", "False"),
            ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
            ("Offset", "-5 -5 10"),
            ("ElementSpacing", "1.5 1.5 3"),
            ("DimSize", "2 2 2"),
            ("HeaderSize", header_size),
            ("ElementType", "MET_USHORT"),
            ("ElementDataFile", data_file),
        ])
    };
    // HeaderSize = 7: seven bytes of something else precede the voxels.
    put(dir.path(), "ct.raw", &[b"ignored".as_slice(), &be].concat());
    let a = read(&put(dir.path(), "ct.mhd", header("ct.raw", "7").as_bytes()));
    // HeaderSize = -1: the voxels are the last bytes of the file, whatever precedes them.
    put(
        dir.path(),
        "data/tail.raw",
        &[b"13 bytes junk".as_slice(), &be].concat(),
    );
    let b = read(&put(
        dir.path(),
        "tail.mhd",
        header("data/tail.raw", "-1").as_bytes(),
    ));
    for v in [&a, &b] {
        assert_eq!(*v.data, expected);
        assert_eq!(v.spacing_mm, [1.5, 1.5, 3.0]);
        assert_close(
            world(v, 1, 1, 1),
            [-3.5, -3.5, 13.0],
            1e-12,
            "voxel (1,1,1)",
        );
    }
}

#[test]
fn metaimage_plastimatch_zlib_with_and_without_compressed_size() {
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<i16> = (0..8).map(|v| v * 250 - 1024).collect();
    let le: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let z = zlib(&le);
    let size = z.len().to_string();
    for (name, with_size) in [("sized.mha", true), ("unsized.mha", false)] {
        let mut fields = vec![
            ("ObjectType", "Image"),
            ("NDims", "3"),
            ("BinaryData", "True"),
            ("BinaryDataByteOrderMSB", "False"),
            ("CompressedData", "True"),
        ];
        if with_size {
            fields.push(("CompressedDataSize", size.as_str()));
        }
        fields.extend([
            ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
            ("Offset", "-249.51171875 -456.51171875 -190"),
            ("CenterOfRotation", "0 0 0"),
            ("AnatomicalOrientation", "RAI"),
            ("ElementSpacing", "0.9765625 0.9765625 2.5"),
            ("DimSize", "2 2 2"),
            ("ElementType", "MET_SHORT"),
            ("ElementDataFile", "LOCAL"),
        ]);
        let bytes = [mha_text(&fields).into_bytes(), z.clone()].concat();
        let v = read(&put(dir.path(), name, &bytes));
        let expected: Vec<f32> = values.iter().map(|&v| f32::from(v)).collect();
        assert_eq!(*v.data, expected, "{name}");
        assert_close(
            world(&v, 1, 1, 1),
            [-248.53515625, -455.53515625, -187.5],
            1e-12,
            name,
        );
    }
}

#[test]
fn metaimage_two_dimensional_is_one_slice() {
    let dir = tempfile::tempdir().unwrap();
    let header = mha_text(&[
        ("ObjectType", "Image"),
        ("NDims", "2"),
        ("BinaryData", "True"),
        ("BinaryDataByteOrderMSB", "False"),
        ("TransformMatrix", "0 1 1 0"),
        ("Offset", "1 2"),
        ("ElementSpacing", "0.5 0.25"),
        ("DimSize", "3 2"),
        ("ElementType", "MET_FLOAT"),
        ("ElementDataFile", "LOCAL"),
    ]);
    let data: Vec<u8> = (0..6)
        .flat_map(|v| (v as f32 * 0.5).to_le_bytes())
        .collect();
    let v = read(&put(
        dir.path(),
        "slice.mha",
        &[header.as_bytes(), &data].concat(),
    ));
    assert_eq!(v.dims, [3, 2, 1]);
    assert_close(column(&v, 0), [0.0, 1.0, 0.0], 1e-12, "i");
    assert_close(column(&v, 1), [1.0, 0.0, 0.0], 1e-12, "j");
    assert_close(column(&v, 2), [0.0, 0.0, 1.0], 1e-12, "k");
    // (2,1): (1,2) + 2*0.5*(0,1) + 1*0.25*(1,0).
    assert_close(world(&v, 2, 1, 0), [1.25, 3.0, 0.0], 1e-12, "voxel (2,1)");
    assert_eq!(v.at(2, 1, 0), 2.5);
}

// ---------------------------------------------------------------------------------------------
// NRRD fixtures

#[test]
fn nrrd_every_type_spelling_both_endians_raw_gzip_and_text() {
    let dir = tempfile::tempdir().unwrap();
    let mut n = 0;
    for ty in TYPES {
        for spelling in ty.nrrd_spellings() {
            for big in [false, true] {
                let endian = if big { "big" } else { "little" };
                let data = ty.bytes(big);
                for (encoding, payload) in [
                    ("raw", data.clone()),
                    ("gzip", gzip(&data)),
                    ("gz", gzip(&data)),
                    ("text", ty.text().into_bytes()),
                ] {
                    let type_line = format!("type: {spelling}");
                    let endian_line = format!("endian: {endian}");
                    let encoding_line = format!("encoding: {encoding}");
                    let bytes = nrrd_file(
                        &[
                            &type_line,
                            "dimension: 3",
                            "sizes: 2 2 1",
                            &endian_line,
                            &encoding_line,
                        ],
                        &payload,
                    );
                    n += 1;
                    let path = put(dir.path(), &format!("t{n}.nrrd"), &bytes);
                    let v = read(&path);
                    let what = format!("{spelling} {endian} {encoding}");
                    assert_eq!(v.dims, [2, 2, 1], "{what}");
                    assert_eq!(*v.data, ty.expected(), "{what}");
                    assert_eq!(v.spacing_mm, [1.0; 3], "{what}");
                    assert_eq!(v.direction, Volume::identity_direction(), "{what}");
                }
            }
        }
    }
}

#[test]
fn nrrd_from_slicer_gzip_lps() {
    // The same grid as the ITK MetaImage fixture, as 3D Slicer writes it.
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<i16> = (0..12).map(|v| v * 10 - 1000).collect();
    let le: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let bytes = nrrd_file(
        &[
            "# Complete NRRD file format specification at:",
            "# http://teem.sourceforge.net/nrrd/format.html",
            "type: short",
            "dimension: 3",
            "space: left-posterior-superior",
            "sizes: 3 2 2",
            "space directions: (0,0.5,0) (-0.75,0,0) (0,0,2)",
            "kinds: domain domain domain",
            "endian: little",
            "encoding: gzip",
            "space units: \"mm\" \"mm\" \"mm\"",
            "space origin: (-10,20.5,-30)",
            "measurement frame: (1,0,0) (0,1,0) (0,0,1)",
            "DICOM_0008_0060:=CT",
        ],
        &gzip(&le),
    );
    let v = read(&put(dir.path(), "slicer.nrrd", &bytes));
    assert_eq!(v.dims, [3, 2, 2]);
    for (a, b) in v.spacing_mm.iter().zip([0.5, 0.75, 2.0]) {
        assert!((a - b).abs() < 1e-12);
    }
    assert_close(column(&v, 0), [0.0, 1.0, 0.0], 1e-12, "i");
    assert_close(column(&v, 1), [-1.0, 0.0, 0.0], 1e-12, "j");
    assert_close(
        world(&v, 2, 1, 1),
        [-10.75, 21.5, -28.0],
        1e-9,
        "voxel (2,1,1)",
    );
    assert_eq!(v.at(2, 1, 1), f32::from(values[2 + 3 * (1 + 2)]));
}

#[test]
fn nrrd_ras_and_las_are_converted_to_lps() {
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<f32> = (0..24).map(|v| v as f32 - 12.5).collect();
    let le: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let file = |space: &str| {
        let space_line = format!("space: {space}");
        nrrd_file(
            &[
                "type: float",
                "dimension: 3",
                &space_line,
                "sizes: 3 2 4",
                "space directions: (0,1.2,0) (-0.9,0,0) (0,0,2.5)",
                "kinds: domain domain domain",
                "endian: little",
                "encoding: raw",
                "space origin: (10,-20,30)",
            ],
            &le,
        )
    };
    // Voxel (2,1,3) in the file's space: (10,-20,30) + 2*(0,1.2,0) + (-0.9,0,0) + 3*(0,0,2.5)
    // = (9.1, -17.6, 37.5). RAS -> LPS negates x and y; LAS -> LPS negates y.
    let ras = read(&put(
        dir.path(),
        "ras.nrrd",
        &file("right-anterior-superior"),
    ));
    assert_close(
        world(&ras, 2, 1, 3),
        [-9.1, 17.6, 37.5],
        1e-9,
        "RAS voxel (2,1,3)",
    );
    assert_close(
        world(&ras, 0, 0, 0),
        [-10.0, 20.0, 30.0],
        1e-12,
        "RAS origin",
    );
    assert_close(column(&ras, 0), [0.0, -1.0, 0.0], 1e-12, "RAS i");
    assert_eq!(ras.at(2, 1, 3), values[2 + 3 * (1 + 2 * 3)]);
    let las = read(&put(dir.path(), "las.nrrd", &file("LAS")));
    assert_close(
        world(&las, 2, 1, 3),
        [9.1, 17.6, 37.5],
        1e-9,
        "LAS voxel (2,1,3)",
    );
    let lps = read(&put(dir.path(), "lps.nrrd", &file("LPS")));
    assert_close(
        world(&lps, 2, 1, 3),
        [9.1, -17.6, 37.5],
        1e-9,
        "LPS voxel (2,1,3)",
    );
    for space in ["scanner-xyz", "3D-right-handed"] {
        let v = read(&put(dir.path(), "frame.nrrd", &file(space)));
        assert_close(world(&v, 2, 1, 3), [9.1, -17.6, 37.5], 1e-9, space);
    }
}

#[test]
fn nhdr_with_detached_raw_line_and_byte_skips() {
    let dir = tempfile::tempdir().unwrap();
    let values = [0u16, 1, 513, 40000, 65535, 2, 3, 4];
    let be: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
    let expected: Vec<f32> = values.iter().map(|&v| f32::from(v)).collect();
    let header = |extra: &[&str]| {
        let mut lines = vec![
            "NRRD0005",
            "# detached header, as unu make writes it",
            "type: unsigned short",
            "dimension: 3",
            "space: left-posterior-superior",
            "sizes: 2 2 2",
            "space directions: (1.5,0,0) (0,1.5,0) (0,0,3)",
            "space origin: (-5,-5,10)",
            "kinds: space space space",
            "endian: big",
        ];
        lines.extend(extra);
        lines.join("\n") + "\n"
    };
    // Two lines, then three bytes, then the voxels.
    put(
        dir.path(),
        "ct.raw",
        &[b"line one\nline two\nXYZ".as_slice(), &be].concat(),
    );
    let a = read(&put(
        dir.path(),
        "ct.nhdr",
        header(&[
            "encoding: raw",
            "line skip: 2",
            "byte skip: 3",
            "data file: ct.raw",
        ])
        .as_bytes(),
    ));
    // byte skip -1: the voxels end the file.
    put(
        dir.path(),
        "sub/end.raw",
        &[b"seventeen bytes!!".as_slice(), &be].concat(),
    );
    let b = read(&put(
        dir.path(),
        "end.nhdr",
        header(&["encoding: raw", "byte skip: -1", "datafile: sub/end.raw"]).as_bytes(),
    ));
    // gzip: byte skip counts decompressed bytes.
    put(
        dir.path(),
        "ct.raw.gz",
        &gzip(&[b"skip".as_slice(), &be].concat()),
    );
    let c = read(&put(
        dir.path(),
        "gz.nhdr",
        header(&["encoding: gzip", "byte skip: 4", "data file: ct.raw.gz"]).as_bytes(),
    ));
    for v in [&a, &b, &c] {
        assert_eq!(*v.data, expected);
        assert_close(
            world(v, 1, 1, 1),
            [-3.5, -3.5, 13.0],
            1e-12,
            "voxel (1,1,1)",
        );
    }
}

#[test]
fn nrrd_spacings_axis_mins_centers_and_two_dimensions() {
    let dir = tempfile::tempdir().unwrap();
    // No space: spacings and axis mins place the grid; cell-centred axes start half a step in.
    let bytes = nrrd_file(
        &[
            "type: uchar",
            "dimension: 3",
            "sizes: 2 1 2",
            "spacings: 0.5 1 2",
            "axis mins: 1 2 3",
            "centers: cell cell node",
            "encoding: ascii",
        ],
        b"1 2\n3 4\n",
    );
    let v = read(&put(dir.path(), "mins.nrrd", &bytes));
    assert_eq!(*v.data, [1.0, 2.0, 3.0, 4.0]);
    assert_eq!(v.spacing_mm, [0.5, 1.0, 2.0]);
    assert_close(v.origin_mm, [1.25, 2.5, 3.0], 1e-12, "origin");

    let bytes = nrrd_file(
        &[
            "type: float",
            "dimension: 2",
            "sizes: 3 2",
            "spacings: 0.5 0.25",
            "endian: little",
            "encoding: raw",
        ],
        &(0..6)
            .flat_map(|v| (v as f32).to_le_bytes())
            .collect::<Vec<_>>(),
    );
    let v = read(&put(dir.path(), "flat.nrrd", &bytes));
    assert_eq!(v.dims, [3, 2, 1]);
    assert_eq!(v.spacing_mm, [0.5, 0.25, 1.0]);
    assert_eq!(v.at(2, 1, 0), 5.0);

    // 2-D in 3-D space: the slice normal completes the frame.
    let bytes = nrrd_file(
        &[
            "type: float",
            "dimension: 2",
            "space: left-posterior-superior",
            "sizes: 3 2",
            "space directions: (0,2,0) (1,0,0)",
            "space origin: (5,6,7)",
            "endian: little",
            "encoding: raw",
        ],
        &(0..6)
            .flat_map(|v| (v as f32).to_le_bytes())
            .collect::<Vec<_>>(),
    );
    let v = read(&put(dir.path(), "plane.nrrd", &bytes));
    assert_eq!(v.spacing_mm, [2.0, 1.0, 1.0]);
    assert_close(column(&v, 2), [0.0, 0.0, -1.0], 1e-12, "normal");
    assert_close(world(&v, 2, 1, 0), [6.0, 10.0, 7.0], 1e-12, "voxel (2,1)");
}

// ---------------------------------------------------------------------------------------------
// MetaImage errors

#[test]
fn metaimage_truncated_data_says_expected_and_found() {
    let dir = tempfile::tempdir().unwrap();
    let p = put(
        dir.path(),
        "short.mha",
        &[itk_mha(&[]).into_bytes(), vec![0; 10]].concat(),
    );
    read_err(&p, &["truncated", "expected 16 bytes", "found 10"]);

    put(dir.path(), "short.raw", &[0; 5]);
    let p = put(
        dir.path(),
        "short.mhd",
        itk_mha(&[("ElementDataFile", Some("short.raw"))]).as_bytes(),
    );
    let m = read_err(&p, &["short.raw", "expected 16 bytes", "found 5"]);
    assert!(m.contains("short.mhd"), "{m}");

    let p = put(
        dir.path(),
        "end.mhd",
        itk_mha(&[
            ("ElementDataFile", Some("short.raw")),
            ("HeaderSize", Some("-1")),
        ])
        .as_bytes(),
    );
    read_err(&p, &["short.raw", "expected 16 bytes", "found 5"]);

    // A zlib stream cut short, and a complete one that holds too few bytes.
    let z = zlib(&shorts());
    let p = put(
        dir.path(),
        "cut.mha",
        &[
            itk_mha(&[("CompressedData", Some("True"))]).into_bytes(),
            z[..z.len() / 2].to_vec(),
        ]
        .concat(),
    );
    read_err(&p, &["zlib", "of 16 expected bytes"]);
    let p = put(
        dir.path(),
        "few.mha",
        &[
            itk_mha(&[("CompressedData", Some("True"))]).into_bytes(),
            zlib(&shorts()[..8]),
        ]
        .concat(),
    );
    read_err(&p, &["truncated", "expected 16 bytes, found 8"]);
    let p = put(
        dir.path(),
        "size.mha",
        &[
            itk_mha(&[
                ("CompressedData", Some("True")),
                ("CompressedDataSize", Some("5000")),
            ])
            .into_bytes(),
            z.clone(),
        ]
        .concat(),
    );
    read_err(&p, &["CompressedDataSize", "expected 5000 bytes"]);
}

#[test]
fn metaimage_header_errors_name_field_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<Case> = vec![
        (
            "no_dims.mha",
            vec![("DimSize", None)],
            vec!["DimSize", "missing"],
        ),
        (
            "no_type.mha",
            vec![("ElementType", None)],
            vec!["ElementType", "missing"],
        ),
        (
            "no_ndims.mha",
            vec![("NDims", None)],
            vec!["NDims", "missing"],
        ),
        (
            "two.mha",
            vec![("DimSize", Some("2 3"))],
            vec!["DimSize", "`2 3`", "2 numbers", "NDims = 3"],
        ),
        (
            "sp2.mha",
            vec![("ElementSpacing", Some("1 1"))],
            vec!["ElementSpacing", "`1 1`"],
        ),
        (
            "tm.mha",
            vec![("TransformMatrix", Some("1 0 0 1"))],
            vec!["TransformMatrix", "4 numbers"],
        ),
        (
            "long.mha",
            vec![("ElementType", Some("MET_LONG"))],
            vec!["ElementType", "MET_LONG"],
        ),
        (
            "ulong.mha",
            vec![("ElementType", Some("MET_ULONG"))],
            vec!["ElementType", "MET_ULONG"],
        ),
        (
            "ll.mha",
            vec![("ElementType", Some("MET_LONG_LONG"))],
            vec!["ElementType", "MET_LONG_LONG"],
        ),
        (
            "arr.mha",
            vec![("ElementType", Some("MET_FLOAT_ARRAY"))],
            vec!["ElementType", "MET_FLOAT_ARRAY"],
        ),
        (
            "chan.mha",
            vec![("ElementNumberOfChannels", Some("3"))],
            vec!["ElementNumberOfChannels", "3 channels"],
        ),
        (
            "ovf.mha",
            vec![("DimSize", Some("4294967296 4294967296 4294967296"))],
            vec!["DimSize", "overflow"],
        ),
        (
            "ovfb.mha",
            vec![
                ("DimSize", Some("2147483648 2147483648 2")),
                ("ElementType", Some("MET_DOUBLE")),
            ],
            vec!["DimSize", "overflow"],
        ),
        (
            "zero.mha",
            vec![("DimSize", Some("0 2 2"))],
            vec!["DimSize", "`0`"],
        ),
        (
            "neg.mha",
            vec![("DimSize", Some("-2 2 2"))],
            vec!["DimSize", "`-2`"],
        ),
        (
            "sp0.mha",
            vec![("ElementSpacing", Some("1 0 1"))],
            vec!["ElementSpacing", "spacing 0"],
        ),
        (
            "spn.mha",
            vec![("ElementSpacing", Some("1 1 -2.5"))],
            vec!["ElementSpacing", "-2.5"],
        ),
        (
            "spnan.mha",
            vec![("ElementSpacing", Some("nan 1 1"))],
            vec!["ElementSpacing", "`nan`"],
        ),
        (
            "esz.mha",
            vec![("ElementSpacing", None), ("ElementSize", Some("1 0 1"))],
            vec!["ElementSize", "spacing 0"],
        ),
        (
            "sing.mha",
            vec![("TransformMatrix", Some("1 0 0 1 0 0 0 0 1"))],
            vec!["TransformMatrix", "singular"],
        ),
        (
            "zcol.mha",
            vec![("TransformMatrix", Some("0 0 0 0 1 0 0 0 1"))],
            vec!["TransformMatrix", "axis 0"],
        ),
        (
            "off.mha",
            vec![("Offset", Some("1 2 x"))],
            vec!["Offset", "`x`"],
        ),
        ("nd4.mha", vec![("NDims", Some("4"))], vec!["NDims", "`4`"]),
        (
            "hs.mha",
            vec![("HeaderSize", Some("-2"))],
            vec!["HeaderSize", "-2"],
        ),
        (
            "list.mha",
            vec![("ElementDataFile", Some("LIST"))],
            vec!["ElementDataFile", "LIST"],
        ),
        (
            "pat.mha",
            vec![("ElementDataFile", Some("slice%03d.raw 1 10 1"))],
            vec!["ElementDataFile", "slice%03d.raw"],
        ),
        (
            "gone.mha",
            vec![("ElementDataFile", Some("nothere.raw"))],
            vec!["ElementDataFile", "nothere.raw"],
        ),
        (
            "ascii.mha",
            vec![("BinaryData", Some("False"))],
            vec!["BinaryData", "False"],
        ),
        (
            "obj.mha",
            vec![("ObjectType", Some("Tube"))],
            vec!["ObjectType", "Tube"],
        ),
        (
            "bool.mha",
            vec![("CompressedData", Some("Maybe"))],
            vec!["CompressedData", "Maybe"],
        ),
    ];
    for (name, edits, needles) in cases {
        let p = put(
            dir.path(),
            name,
            &[itk_mha(&edits).into_bytes(), shorts()].concat(),
        );
        read_err(&p, &needles);
    }
}

#[test]
fn metaimage_non_finite_voxels_and_non_headers_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    for (name, bad, needle) in [
        ("nan.mha", f32::NAN, "NaN"),
        ("inf.mha", f32::INFINITY, "inf"),
    ] {
        let mut data = [1.0f32; 8];
        data[1] = bad;
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        let p = put(
            dir.path(),
            name,
            &[
                itk_mha(&[("ElementType", Some("MET_FLOAT"))]).into_bytes(),
                bytes,
            ]
            .concat(),
        );
        read_err(&p, &["data", "(1, 0, 0)", needle, "not finite"]);
    }
    // Without ElementDataFile the header never ends.
    let p = put(
        dir.path(),
        "no_file.mha",
        itk_mha(&[("ElementDataFile", None)]).as_bytes(),
    );
    read_err(&p, &["ElementDataFile", "missing"]);
    let p = put(dir.path(), "junk.mha", &[0u8, 159, 146, 150, 255, 0, 1, 2]);
    read_err(&p, &["not"]);
    let p = put(dir.path(), "prose.mha", b"this is not a header\n");
    read_err(&p, &["line 1", "Key = Value"]);
    let p = put(dir.path(), "empty.mha", b"");
    read_err(&p, &["empty"]);
    let p = dir.path().join("absent.mha");
    read_err(&p, &["No such file"]);
}

// ---------------------------------------------------------------------------------------------
// NRRD errors

#[test]
fn nrrd_truncated_data_says_expected_and_found() {
    let dir = tempfile::tempdir().unwrap();
    let p = put(dir.path(), "short.nrrd", &nrrd_edit(&[], &[0; 10]));
    read_err(&p, &["truncated", "expected 16 bytes", "found 10"]);

    put(dir.path(), "short.raw", &[0; 5]);
    let p = put(
        dir.path(),
        "short.nhdr",
        &nrrd_edit(&[("data file", Some("short.raw"))], &[]),
    );
    read_err(&p, &["short.raw", "expected 16 bytes", "found 5"]);
    let p = put(
        dir.path(),
        "end.nhdr",
        &nrrd_edit(
            &[("data file", Some("short.raw")), ("byte skip", Some("-1"))],
            &[],
        ),
    );
    read_err(&p, &["short.raw", "expected 16 bytes", "found 5"]);

    let z = gzip(&shorts());
    let p = put(
        dir.path(),
        "cut.nrrd",
        &nrrd_edit(&[("encoding", Some("gzip"))], &z[..z.len() / 2]),
    );
    read_err(&p, &["gzip", "of 16 expected bytes"]);
    let p = put(
        dir.path(),
        "few.nrrd",
        &nrrd_edit(&[("encoding", Some("gzip"))], &gzip(&shorts()[..6])),
    );
    read_err(&p, &["truncated", "expected 16 bytes, found 6"]);
    let p = put(
        dir.path(),
        "few.txt.nrrd",
        &nrrd_edit(&[("encoding", Some("text"))], b"1 2 3"),
    );
    read_err(&p, &["truncated", "expected 8 values, found 3"]);
    let p = put(
        dir.path(),
        "word.nrrd",
        &nrrd_edit(&[("encoding", Some("text"))], b"1 2 x3 4 5 6 7 8"),
    );
    read_err(&p, &["text", "`x3`"]);
    let p = put(
        dir.path(),
        "range.nrrd",
        &nrrd_edit(&[("encoding", Some("text"))], b"1 2 3 4 5 6 7 40000"),
    );
    read_err(&p, &["text", "`40000`"]);
    let p = put(
        dir.path(),
        "lines.nrrd",
        &nrrd_edit(&[("line skip", Some("3"))], b"one line\n"),
    );
    read_err(&p, &["line skip 3"]);
}

#[test]
fn nrrd_header_errors_name_field_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<Case> = vec![
        (
            "no_sizes.nrrd",
            vec![("sizes", None)],
            vec!["sizes", "missing"],
        ),
        (
            "no_type.nrrd",
            vec![("type", None)],
            vec!["type", "missing"],
        ),
        (
            "no_enc.nrrd",
            vec![("encoding", None)],
            vec!["encoding", "missing"],
        ),
        (
            "no_dim.nrrd",
            vec![("dimension", None)],
            vec!["dimension", "missing"],
        ),
        (
            "no_endian.nrrd",
            vec![("endian", None)],
            vec!["endian", "missing"],
        ),
        (
            "sizes.nrrd",
            vec![("sizes", Some("2 2"))],
            vec!["sizes", "`2 2`", "2 entries"],
        ),
        (
            "i64.nrrd",
            vec![("type", Some("int64"))],
            vec!["type", "int64"],
        ),
        (
            "ll.nrrd",
            vec![("type", Some("long long"))],
            vec!["type", "long long"],
        ),
        (
            "block.nrrd",
            vec![("type", Some("block"))],
            vec!["type", "block"],
        ),
        (
            "bz.nrrd",
            vec![("encoding", Some("bzip2"))],
            vec!["encoding", "bzip2"],
        ),
        (
            "hex.nrrd",
            vec![("encoding", Some("hex"))],
            vec!["encoding", "hex"],
        ),
        (
            "endian.nrrd",
            vec![("endian", Some("middle"))],
            vec!["endian", "middle"],
        ),
        (
            "vector.nrrd",
            vec![
                ("dimension", Some("4")),
                ("sizes", Some("3 2 2 2")),
                ("kinds", Some("vector domain domain domain")),
                ("space directions", Some("none (1,0,0) (0,1,0) (0,0,1)")),
            ],
            vec!["kinds", "axis 0", "`vector`", "not spatial"],
        ),
        (
            "rgb.nrrd",
            vec![("kinds", Some("domain domain RGB-color"))],
            vec!["kinds", "axis 2", "RGB-color"],
        ),
        (
            "kinds2.nrrd",
            vec![("kinds", Some("domain domain"))],
            vec!["kinds", "2 entries"],
        ),
        (
            "dim4.nrrd",
            vec![
                ("dimension", Some("4")),
                ("sizes", Some("2 2 2 2")),
                ("kinds", None),
            ],
            vec!["dimension", "4"],
        ),
        (
            "none.nrrd",
            vec![("space directions", Some("(1,0,0) none (0,0,1)"))],
            vec!["space directions", "axis 1", "none"],
        ),
        (
            "dirs2.nrrd",
            vec![("space directions", Some("(1,0,0) (0,1,0)"))],
            vec!["space directions", "2 entries"],
        ),
        (
            "comp.nrrd",
            vec![("space directions", Some("(1,0) (0,1,0) (0,0,1)"))],
            vec!["space directions", "2 components"],
        ),
        (
            "nanv.nrrd",
            vec![("space directions", Some("(nan,0,0) (0,1,0) (0,0,1)"))],
            vec!["space directions", "`nan`"],
        ),
        (
            "zerov.nrrd",
            vec![("space directions", Some("(0,0,0) (0,1,0) (0,0,1)"))],
            vec!["space directions", "axis 0"],
        ),
        (
            "sing.nrrd",
            vec![("space directions", Some("(1,0,0) (2,0,0) (0,0,1)"))],
            vec!["space directions", "singular"],
        ),
        (
            "ovf.nrrd",
            vec![("sizes", Some("4294967296 4294967296 4294967296"))],
            vec!["sizes", "overflow"],
        ),
        (
            "zero.nrrd",
            vec![("sizes", Some("2 0 2"))],
            vec!["sizes", "`0`"],
        ),
        (
            "sp0.nrrd",
            vec![
                ("space directions", None),
                ("space", None),
                ("spacings", Some("1 0 1")),
            ],
            vec!["spacings", "spacing 0"],
        ),
        (
            "spnan.nrrd",
            vec![
                ("space directions", None),
                ("space", None),
                ("spacings", Some("nan 1 1")),
            ],
            vec!["spacings", "NaN"],
        ),
        (
            "origin.nrrd",
            vec![("space origin", Some("(0,0)"))],
            vec!["space origin", "2 components"],
        ),
        (
            "space.nrrd",
            vec![("space", Some("3D-left-handed"))],
            vec!["space", "3D-left-handed"],
        ),
        (
            "units.nrrd",
            vec![("space units", Some("\"cm\" \"cm\" \"cm\""))],
            vec!["space units", "cm"],
        ),
        (
            "gone.nrrd",
            vec![("data file", Some("missing.raw"))],
            vec!["data file", "missing.raw"],
        ),
        (
            "list.nrrd",
            vec![("data file", Some("LIST"))],
            vec!["data file", "LIST"],
        ),
        (
            "pat.nrrd",
            vec![("data file", Some("slice%03d.raw 1 8 1"))],
            vec!["data file", "slice%03d.raw"],
        ),
        (
            "bskip.nrrd",
            vec![("encoding", Some("gzip")), ("byte skip", Some("-1"))],
            vec!["byte skip", "-1"],
        ),
        (
            "lskip.nrrd",
            vec![("line skip", Some("-1"))],
            vec!["line skip", "-1"],
        ),
    ];
    for (name, edits, needles) in cases {
        let p = put(dir.path(), name, &nrrd_edit(&edits, &shorts()));
        read_err(&p, &needles);
    }
}

#[test]
fn nrrd_non_finite_voxels_and_non_headers_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let mut data = [1.0f32; 8];
    data[6] = f32::NAN;
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    let p = put(
        dir.path(),
        "nan.nrrd",
        &nrrd_edit(&[("type", Some("float"))], &bytes),
    );
    read_err(&p, &["data", "(0, 1, 1)", "NaN", "not finite"]);
    let p = put(dir.path(), "magic.nrrd", b"NRRX0004\ntype: short\n\n");
    read_err(&p, &["not a NRRD file", "NRRX0004"]);
    let p = put(dir.path(), "junk.nrrd", &[0u8, 159, 146, 150, 255, 0]);
    read_err(&p, &["not a NRRD file"]);
    let p = put(dir.path(), "colon.nrrd", b"NRRD0004\ntype short\n\n");
    read_err(&p, &["line 2", "field: value"]);
    let p = dir.path().join("absent.nhdr");
    read_err(&p, &["No such file"]);
}
