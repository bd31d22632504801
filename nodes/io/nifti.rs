//! NIfTI-1 reader (`.nii`, `.nii.gz`): the header and voxels through the `nifti` crate, the
//! voxel-to-world affine by the standard's three methods, converted from RAS to LPS.
//!
//! The affine comes from the sform when `sform_code > 0`, else from the qform (quaternion,
//! pixdim and qfac = pixdim[0]) when `qform_code > 0`, else from pixdim alone (method 1, kept
//! for ANALYZE files). NIfTI world space is RAS+, drr's is DICOM LPS, so the first two rows of
//! the affine are negated. Spacing is the column norms of its 3x3 part, direction the
//! normalised columns (a sheared sform stays sheared), origin its translation.

use std::fs::File;
use std::io::{self, BufRead, BufReader, Read};
use std::path::Path;

use flate2::read::GzDecoder;
use nifti::{DataElement, InMemNiftiVolume, NiftiError, NiftiHeader, NiftiType};

use super::{Progress, ReadError};
use crate::geometry::Vec3;
use crate::volume::{Units, Volume};

/// Size of the NIfTI-1 header in bytes (`sizeof_hdr`).
const HEADER_BYTES: usize = 348;
/// `sizeof_hdr` of a NIfTI-2 header, which this reader does not parse.
const NIFTI2_HEADER_BYTES: i32 = 540;

/// Counts bytes read from the file (compressed bytes for `.nii.gz`) and reports them.
struct Counting<'a, R> {
    inner: R,
    done: u64,
    progress: &'a dyn Progress,
}

impl<R: Read> Read for Counting<'_, R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.done += n as u64;
        self.progress.advance(self.done);
        Ok(n)
    }
}

pub fn read(path: &Path, progress: &dyn Progress) -> Result<Volume, ReadError> {
    let file = File::open(path).map_err(|e| ReadError::io(path, e))?;
    let file_bytes = file.metadata().map_err(|e| ReadError::io(path, e))?.len();
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    progress.start_bytes(&format!("reading {name}"), file_bytes);
    let mut counting = BufReader::new(Counting {
        inner: file,
        done: 0,
        progress,
    });
    // By content: `read_volume` has checked it against the name.
    let gz = counting
        .fill_buf()
        .map_err(|e| ReadError::io(path, e))?
        .starts_with(&[0x1f, 0x8b]);
    let result = if gz {
        read_from(path, GzDecoder::new(counting), Stored::Gzip(file_bytes))
    } else {
        read_from(path, counting, Stored::Plain(file_bytes))
    };
    progress.finish();
    result
}

/// Whether the gzip file at `path` inflates to a NIfTI header (for a name drr does not know).
pub(crate) fn is_gzipped_nifti(path: &Path) -> bool {
    let Ok(file) = File::open(path) else {
        return false;
    };
    let mut head = Vec::with_capacity(super::sniff::SNIFF_BYTES);
    let read = GzDecoder::new(BufReader::new(file))
        .take(super::sniff::SNIFF_BYTES as u64)
        .read_to_end(&mut head);
    read.is_ok() && matches!(super::Content::of(&head), super::Content::Nifti1)
}

/// How the file stores the header and voxels, and its length in bytes.
#[derive(Clone, Copy)]
enum Stored {
    Plain(u64),
    Gzip(u64),
}

fn read_from(path: &Path, mut source: impl Read, stored: Stored) -> Result<Volume, ReadError> {
    let header = read_header(path, &mut source)?;
    let dims = dims_of(path, &header)?;
    let spatial_unit_mm = spatial_unit_mm(path, header.xyzt_units)?;
    let datatype = supported_datatype(path, header.datatype)?;
    // The nifti crate sizes the data by bitpix and reads it by datatype: they must agree.
    let bits = 8 * datatype.size_of();
    if header.bitpix as i64 != bits as i64 {
        return Err(ReadError::field(
            path,
            "bitpix",
            format!(
                "{} contradicts datatype {} ({datatype:?}, {bits} bits)",
                header.bitpix, header.datatype
            ),
        ));
    }

    // Skip the extensions between the header and the voxels.
    let vox_offset = header.vox_offset;
    if !(vox_offset.is_finite() && vox_offset >= HEADER_BYTES as f32) {
        return Err(ReadError::field(
            path,
            "vox_offset",
            format!("{vox_offset} is before the end of the {HEADER_BYTES}-byte header"),
        ));
    }
    let skip_bytes = vox_offset as u64 - HEADER_BYTES as u64;
    let skipped = io::copy(&mut (&mut source).take(skip_bytes), &mut io::sink())
        .map_err(|e| ReadError::io(path, e))?;
    if skipped != skip_bytes {
        return Err(ReadError::field(
            path,
            "vox_offset",
            format!("{vox_offset}: the file ends before the voxel data starts"),
        ));
    }

    let voxel_count = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| ReadError::field(path, "dim", format!("{dims:?} overflows")))?;
    let data_bytes = voxel_count
        .checked_mul(datatype.size_of())
        .ok_or_else(|| ReadError::field(path, "dim", format!("{dims:?} overflows")))?;
    let truncated = |got: u64| {
        ReadError::field(
            path,
            "dim",
            format!(
                "truncated voxel data: {got} of {data_bytes} bytes ({dims:?} voxels of {datatype:?}) after vox_offset {vox_offset}"
            ),
        )
    };
    // Reserve no more than the file can hold, so a header claiming 10^12 voxels over a small
    // file is "truncated", never a huge allocation; past that, memory grows with the data read.
    let at_most = match stored {
        Stored::Plain(len) => {
            let left = len.saturating_sub(vox_offset as u64);
            if left < data_bytes as u64 {
                return Err(truncated(left));
            }
            left
        }
        Stored::Gzip(len) => super::raw::inflated_bound(len),
    };
    let mut bytes = Vec::new();
    bytes
        .try_reserve_exact(data_bytes.min(usize::try_from(at_most).unwrap_or(usize::MAX)))
        .map_err(|e| {
            ReadError::format(
                path,
                format!("cannot allocate {data_bytes} bytes of voxels: {e}"),
            )
        })?;
    let got = source
        .take(data_bytes as u64)
        .read_to_end(&mut bytes)
        .map_err(|e| ReadError::io(path, e))?;
    if got < data_bytes {
        return Err(truncated(got as u64));
    }
    // The standard: slope 0 means unscaled; nifti1_io also treats non-finite values as absent.
    let slope = header.scl_slope as f64;
    let inter = if header.scl_inter.is_finite() {
        header.scl_inter as f64
    } else {
        0.0
    };
    let scaled = slope != 0.0 && slope.is_finite();
    let data: Vec<f32> = match exact_in_f32(datatype) {
        // Samples that f32 holds exactly: converted straight from the bytes on every core, with
        // no copy per step (a 2048x2048x1024 int16 CT is 8 GiB as read, 16 GiB as f32).
        Some(sample) => {
            let endian = match header.endianness {
                nifti::Endianness::Little => super::raw::Endian::Little,
                nifti::Endianness::Big => super::raw::Endian::Big,
            };
            let mut data = Vec::new();
            super::raw::convert(&bytes, sample, endian, &mut data);
            drop(bytes);
            if scaled {
                super::raw::for_each_chunk(&mut data, |v| *v = (*v as f64 * slope + inter) as f32);
            }
            data
        }
        None => {
            let volume = InMemNiftiVolume::from_raw_data(&header, bytes)
                .map_err(|e| nifti_error(path, e))?;
            let raw = wide(path, datatype, volume)?;
            if scaled {
                raw.into_iter()
                    .map(|v| (v * slope + inter) as f32)
                    .collect()
            } else {
                raw.into_iter().map(|v| v as f32).collect()
            }
        }
    };

    let ras_mm = scale_affine(affine_ras(path, &header)?, spatial_unit_mm);
    let (spacing_mm, direction, origin_mm) = decompose_lps(path, &ras_mm)?;
    Volume::new(
        dims,
        spacing_mm,
        origin_mm,
        direction,
        Units::Hounsfield,
        data,
    )
    .map_err(|e| volume_error(path, e))
}

fn read_header(path: &Path, source: &mut impl Read) -> Result<NiftiHeader, ReadError> {
    let mut bytes = [0u8; HEADER_BYTES];
    let mut got = 0;
    while got < HEADER_BYTES {
        match source.read(&mut bytes[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(ReadError::io(path, e)),
        }
    }
    let sizeof_hdr = i32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
    if got >= 4
        && (sizeof_hdr == NIFTI2_HEADER_BYTES || sizeof_hdr.swap_bytes() == NIFTI2_HEADER_BYTES)
    {
        return Err(ReadError::field(
            path,
            "sizeof_hdr",
            format!("{NIFTI2_HEADER_BYTES}: NIfTI-2 files are not supported (only NIfTI-1)"),
        ));
    }
    if got < HEADER_BYTES {
        return Err(ReadError::format(
            path,
            format!("truncated NIfTI header: {got} of {HEADER_BYTES} bytes"),
        ));
    }
    let header = NiftiHeader::from_reader(&bytes[..]).map_err(|e| match e {
        NiftiError::InvalidFormat => ReadError::field(
            path,
            "magic",
            format!(
                "{:?} is not a NIfTI-1 magic (\"n+1\" or \"ni1\")",
                String::from_utf8_lossy(&bytes[344..348])
            ),
        ),
        e => nifti_error(path, e),
    })?;
    if header.sizeof_hdr != HEADER_BYTES as i32 {
        return Err(ReadError::field(
            path,
            "sizeof_hdr",
            format!("{} (expected {HEADER_BYTES})", header.sizeof_hdr),
        ));
    }
    if &header.magic == nifti::header::MAGIC_CODE_NI1 {
        return Err(ReadError::field(
            path,
            "magic",
            "\"ni1\": a header with a separate .img file; only single-file .nii is supported",
        ));
    }
    Ok(header)
}

/// `dim[1..=3]`, requiring every dimension past the third to be 1 (a single volume).
fn dims_of(path: &Path, header: &NiftiHeader) -> Result<[usize; 3], ReadError> {
    // The crate reads dim as u16; the file's field is signed.
    let dim: Vec<i64> = header.dim.iter().map(|&d| d as i16 as i64).collect();
    let rank = dim[0];
    if !(1..=7).contains(&rank) {
        return Err(ReadError::field(
            path,
            "dim[0]",
            format!("{rank} dimensions (must be 1 to 7)"),
        ));
    }
    let rank = rank as usize;
    for (k, &d) in dim.iter().enumerate().take(rank + 1).skip(1) {
        if d < 1 {
            return Err(ReadError::field(
                path,
                format!("dim[{k}]"),
                format!("{d} (must be positive)"),
            ));
        }
    }
    if rank > 3 {
        let extra: i64 = dim[4..=rank].iter().product();
        if extra != 1 {
            return Err(ReadError::field(
                path,
                "dim",
                format!(
                    "{:?}: {rank}D with {extra} volumes; only a single 3D volume is supported",
                    &dim[..=rank]
                ),
            ));
        }
    }
    let size = |k: usize| if k <= rank { dim[k] as usize } else { 1 };
    Ok([size(1), size(2), size(3)])
}

fn supported_datatype(path: &Path, code: i16) -> Result<NiftiType, ReadError> {
    let t = match code {
        2 => NiftiType::Uint8,
        4 => NiftiType::Int16,
        8 => NiftiType::Int32,
        16 => NiftiType::Float32,
        64 => NiftiType::Float64,
        256 => NiftiType::Int8,
        512 => NiftiType::Uint16,
        768 => NiftiType::Uint32,
        _ => {
            let name = match code {
                1 => "binary",
                32 => "complex64",
                128 => "rgb24",
                1024 => "int64",
                1280 => "uint64",
                1536 => "float128",
                1792 => "complex128",
                2048 => "complex256",
                2304 => "rgba32",
                _ => "unknown",
            };
            return Err(ReadError::field(
                path,
                "datatype",
                format!(
                    "{code} ({name}) is not supported (int8/16/32, uint8/16/32, float32/64 are)"
                ),
            ));
        }
    };
    Ok(t)
}

/// Millimetres per spatial unit of `xyzt_units` (unknown means mm).
fn spatial_unit_mm(path: &Path, xyzt_units: u8) -> Result<f64, ReadError> {
    match xyzt_units & 0x07 {
        0 | 2 => Ok(1.0),
        1 => Ok(1000.0),
        3 => Ok(0.001),
        code => Err(ReadError::field(
            path,
            "xyzt_units",
            format!("{xyzt_units}: spatial unit code {code} is not metres, mm or micrometres"),
        )),
    }
}

/// Voxel index -> RAS world in the file's spatial unit: rows of [m | t].
fn affine_ras(path: &Path, h: &NiftiHeader) -> Result<[[f64; 4]; 3], ReadError> {
    let f = |v: f32| v as f64;
    if h.sform_code > 0 {
        let a = [h.srow_x, h.srow_y, h.srow_z].map(|row| row.map(f));
        if a.iter().flatten().any(|v| !v.is_finite()) {
            return Err(ReadError::field(
                path,
                "srow_x/srow_y/srow_z",
                format!("{a:?} is not finite"),
            ));
        }
        return Ok(a);
    }
    let pixdim = |k: usize| -> Result<f64, ReadError> {
        let d = f(h.pixdim[k]);
        if d.is_finite() && d > 0.0 {
            Ok(d)
        } else {
            Err(ReadError::field(
                path,
                format!("pixdim[{k}]"),
                format!("{d} (voxel size must be positive and finite)"),
            ))
        }
    };
    let (dx, dy, dz) = (pixdim(1)?, pixdim(2)?, pixdim(3)?);
    if h.qform_code > 0 {
        let (b, c, d) = (f(h.quatern_b), f(h.quatern_c), f(h.quatern_d));
        let offset = [f(h.quatern_x), f(h.quatern_y), f(h.quatern_z)];
        if [b, c, d].iter().chain(&offset).any(|v| !v.is_finite()) {
            return Err(ReadError::field(
                path,
                "quatern_b/c/d, qoffset_x/y/z",
                format!(
                    "{:?} is not finite",
                    [b, c, d, offset[0], offset[1], offset[2]]
                ),
            ));
        }
        // As nifti1_io: a = sqrt(1 - b^2 - c^2 - d^2); if that is (nearly) imaginary the
        // quaternion is renormalised to a 180-degree rotation (a = 0).
        let a2 = 1.0 - (b * b + c * c + d * d);
        let (a, b, c, d) = if a2 < 1.0e-7 {
            let n = (b * b + c * c + d * d).sqrt();
            if n == 0.0 {
                (1.0, 0.0, 0.0, 0.0)
            } else {
                (0.0, b / n, c / n, d / n)
            }
        } else {
            (a2.sqrt(), b, c, d)
        };
        let r = [
            [
                a * a + b * b - c * c - d * d,
                2.0 * (b * c - a * d),
                2.0 * (b * d + a * c),
            ],
            [
                2.0 * (b * c + a * d),
                a * a + c * c - b * b - d * d,
                2.0 * (c * d - a * b),
            ],
            [
                2.0 * (b * d - a * c),
                2.0 * (c * d + a * b),
                a * a + d * d - c * c - b * b,
            ],
        ];
        // qfac = pixdim[0]: -1 flips the third axis; the standard treats anything else as 1.
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let scale = [dx, dy, dz * qfac];
        let mut a = [[0.0; 4]; 3];
        for (row, out) in a.iter_mut().enumerate() {
            for col in 0..3 {
                out[col] = r[row][col] * scale[col];
            }
            out[3] = offset[row];
        }
        return Ok(a);
    }
    // Method 1: pixdim scaling only.
    Ok([
        [dx, 0.0, 0.0, 0.0],
        [0.0, dy, 0.0, 0.0],
        [0.0, 0.0, dz, 0.0],
    ])
}

fn scale_affine(a: [[f64; 4]; 3], s: f64) -> [[f64; 4]; 3] {
    a.map(|row| row.map(|v| v * s))
}

/// Spacing (column norms), direction (normalised columns) and origin in LPS from a RAS affine.
#[allow(clippy::type_complexity)]
fn decompose_lps(
    path: &Path,
    ras: &[[f64; 4]; 3],
) -> Result<([f64; 3], [[f64; 3]; 3], Vec3), ReadError> {
    let lps_sign = [-1.0, -1.0, 1.0];
    let mut spacing_mm = [0.0; 3];
    let mut direction = [[0.0; 3]; 3];
    for col in 0..3 {
        let column: Vec3 = [0, 1, 2].map(|row| ras[row][col] * lps_sign[row]);
        let norm = column.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm.is_finite() && norm > 0.0) {
            return Err(ReadError::field(
                path,
                "sform/qform",
                format!("index axis {col} maps to {column:?} mm (a zero voxel size)"),
            ));
        }
        spacing_mm[col] = norm;
        for row in 0..3 {
            direction[row][col] = column[row] / norm;
        }
    }
    let origin_mm = [0, 1, 2].map(|row| ras[row][3] * lps_sign[row]);
    Ok((spacing_mm, direction, origin_mm))
}

/// The samples of datatypes whose values f32 holds exactly, read as such.
fn exact_in_f32(datatype: NiftiType) -> Option<super::raw::Sample> {
    use super::raw::Sample;
    Some(match datatype {
        NiftiType::Uint8 => Sample::U8,
        NiftiType::Int8 => Sample::I8,
        NiftiType::Int16 => Sample::I16,
        NiftiType::Uint16 => Sample::U16,
        NiftiType::Float32 => Sample::F32,
        _ => return None,
    })
}

/// The voxels of other datatypes, as f64.
fn wide(path: &Path, datatype: NiftiType, volume: InMemNiftiVolume) -> Result<Vec<f64>, ReadError> {
    match datatype {
        NiftiType::Int32 => widen::<i32>(path, volume, |v| v as f64),
        NiftiType::Uint32 => widen::<u32>(path, volume, |v| v as f64),
        _ => widen::<f64>(path, volume, |v| v),
    }
}

fn widen<T: DataElement>(
    path: &Path,
    volume: InMemNiftiVolume,
    to_f64: impl Fn(T) -> f64,
) -> Result<Vec<f64>, ReadError> {
    Ok(volume
        .into_nifti_typed_data::<T>()
        .map_err(|e| nifti_error(path, e))?
        .into_iter()
        .map(to_f64)
        .collect())
}

fn nifti_error(path: &Path, e: NiftiError) -> ReadError {
    match e {
        NiftiError::Io(e) => ReadError::io(path, e),
        NiftiError::InconsistentDim(k, v) => {
            ReadError::field(path, format!("dim[{k}]"), format!("{v} is inconsistent"))
        }
        NiftiError::InvalidCode(field, code) => {
            ReadError::field(path, field, format!("invalid code {code}"))
        }
        e => ReadError::format(path, e.to_string()),
    }
}

fn volume_error(path: &Path, e: crate::volume::VolumeError) -> ReadError {
    match e {
        crate::volume::VolumeError::Field { field, message } => {
            ReadError::field(path, field, message)
        }
    }
}
