//! Pieces the MetaImage and NRRD readers and writers share: sample types, the payload reader
//! (bytes to `f32` in one pass, chunk by chunk, so the raw payload is never held whole),
//! geometry checks, and atomic writes.

use std::fs::File;
use std::io::{self, BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::Path;

use super::{Progress, ReadError};
use crate::geometry::Vec3;
use crate::volume::{Units, Volume, VolumeError};

/// The stored voxel types drr converts to `f32`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Sample {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Sample {
    pub(crate) fn size_bytes(self) -> usize {
        match self {
            Sample::I8 | Sample::U8 => 1,
            Sample::I16 | Sample::U16 => 2,
            Sample::I32 | Sample::U32 | Sample::F32 => 4,
            Sample::F64 => 8,
        }
    }

    /// The range of an integer type (None for floats), for checking text data.
    pub(crate) fn int_range(self) -> Option<(i64, i64)> {
        Some(match self {
            Sample::I8 => (i8::MIN.into(), i8::MAX.into()),
            Sample::U8 => (0, u8::MAX.into()),
            Sample::I16 => (i16::MIN.into(), i16::MAX.into()),
            Sample::U16 => (0, u16::MAX.into()),
            Sample::I32 => (i32::MIN.into(), i32::MAX.into()),
            Sample::U32 => (0, u32::MAX.into()),
            Sample::F32 | Sample::F64 => return None,
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Endian {
    Little,
    Big,
}

/// Appends the samples in `bytes` (a whole number of them) to `out` as `f32`, in slices of
/// [`CHUNK_BYTES`] on as many threads as there are cores: a gigabyte-sized CT converts at the
/// speed it is read, not at one core's.
pub(crate) fn convert(bytes: &[u8], sample: Sample, endian: Endian, out: &mut Vec<f32>) {
    let n = sample.size_bytes();
    let from = out.len();
    out.resize(from + bytes.len() / n, 0.0);
    let dst = &mut out[from..];
    if bytes.len() <= CHUNK_BYTES {
        convert_into(bytes, sample, endian, dst);
        return;
    }
    std::thread::scope(|s| {
        for (b, d) in bytes
            .chunks(CHUNK_BYTES)
            .zip(dst.chunks_mut(CHUNK_BYTES / n))
        {
            s.spawn(move || convert_into(b, sample, endian, d));
        }
    });
}

/// Applies `f` to every value, in slices of [`CHUNK_BYTES`] on as many threads as there are
/// cores.
pub(crate) fn for_each_chunk(data: &mut [f32], f: impl Fn(&mut f32) + Sync) {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per = data.len().div_ceil(threads).max(CHUNK_BYTES / 4);
    std::thread::scope(|s| {
        for part in data.chunks_mut(per) {
            let f = &f;
            s.spawn(move || part.iter_mut().for_each(f));
        }
    });
}

/// The samples in `bytes` as `f32` into `out` (one a sample).
fn convert_into(bytes: &[u8], sample: Sample, endian: Endian, out: &mut [f32]) {
    macro_rules! wide {
        ($t:ty, $n:literal) => {{
            let chunks = bytes.chunks_exact($n);
            // chunks_exact yields exactly $n bytes, so copy_from_slice cannot panic.
            let word = |c: &[u8]| {
                let mut a = [0u8; $n];
                a.copy_from_slice(c);
                a
            };
            match endian {
                Endian::Little => out
                    .iter_mut()
                    .zip(chunks)
                    .for_each(|(o, c)| *o = <$t>::from_le_bytes(word(c)) as f32),
                Endian::Big => out
                    .iter_mut()
                    .zip(chunks)
                    .for_each(|(o, c)| *o = <$t>::from_be_bytes(word(c)) as f32),
            }
        }};
    }
    match sample {
        Sample::I8 => out
            .iter_mut()
            .zip(bytes)
            .for_each(|(o, &b)| *o = b as i8 as f32),
        Sample::U8 => out.iter_mut().zip(bytes).for_each(|(o, &b)| *o = b as f32),
        Sample::I16 => wide!(i16, 2),
        Sample::U16 => wide!(u16, 2),
        Sample::I32 => wide!(i32, 4),
        Sample::U32 => wide!(u32, 4),
        Sample::F32 => wide!(f32, 4),
        Sample::F64 => wide!(f64, 8),
    }
}

/// Bytes converted per step (and per thread): a multiple of every sample size, small enough to
/// stay in cache.
const CHUNK_BYTES: usize = 1 << 20;

/// Bytes read per step: a slice of [`CHUNK_BYTES`] for each core to convert.
fn read_bytes_per_step() -> usize {
    CHUNK_BYTES * std::thread::available_parallelism().map_or(1, |n| n.get().min(32))
}

/// `count * sample size`, or an error naming the field that gave the sizes.
pub(crate) fn payload_bytes(
    path: &Path,
    field: &str,
    count: usize,
    sample: Sample,
) -> Result<usize, ReadError> {
    count.checked_mul(sample.size_bytes()).ok_or_else(|| {
        ReadError::field(
            path,
            field,
            format!("{count} voxels of {} bytes overflow", sample.size_bytes()),
        )
    })
}

/// The most bytes a zlib or gzip stream of `compressed` bytes can inflate to: deflate expands
/// at most 1032:1 (a 258-byte match in two bits), plus slack for stream headers.
pub(crate) fn inflated_bound(compressed: u64) -> u64 {
    compressed.saturating_mul(1032).saturating_add(1024)
}

/// Reads `count` samples from `reader` (positioned at the first) and converts them to `f32`.
/// `source` names the file read in errors; `what` says what the bytes are (e.g. "zlib data").
/// `at_most` bounds the bytes `reader` can yield (what is left of the file, or
/// [`inflated_bound`] of it): memory is reserved up to that and grows only with data actually
/// read, so a header claiming 10^12 voxels over a small file gives "truncated", never a huge
/// allocation. Progress counts payload bytes (decompressed ones for compressed data).
#[allow(clippy::too_many_arguments)]
pub(crate) fn read_samples(
    source: &Path,
    what: &str,
    reader: &mut dyn Read,
    count: usize,
    at_most: u64,
    sample: Sample,
    endian: Endian,
    progress: &dyn Progress,
) -> Result<Vec<f32>, ReadError> {
    let total = payload_bytes(source, "dims", count, sample)?;
    let name = source.file_name().unwrap_or_default().to_string_lossy();
    progress.start_bytes(&format!("reading {name}"), total as u64);
    let upfront =
        count.min(usize::try_from(at_most / sample.size_bytes() as u64).unwrap_or(usize::MAX));
    let result = read_samples_inner(
        source, what, reader, count, upfront, total, sample, endian, progress,
    );
    progress.finish();
    result
}

#[allow(clippy::too_many_arguments)]
fn read_samples_inner(
    source: &Path,
    what: &str,
    reader: &mut dyn Read,
    count: usize,
    upfront: usize,
    total: usize,
    sample: Sample,
    endian: Endian,
    progress: &dyn Progress,
) -> Result<Vec<f32>, ReadError> {
    let mut out = Vec::new();
    // try_reserve: a bogus header must give an error, not an allocation abort.
    let cannot = |e: std::collections::TryReserveError| {
        ReadError::format(source, format!("cannot allocate {count} voxels: {e}"))
    };
    out.try_reserve_exact(upfront).map_err(cannot)?;
    let mut buf = vec![0u8; read_bytes_per_step().min(total)];
    let mut done = 0usize;
    while done < total {
        let want = (total - done).min(buf.len());
        // Beyond the upfront reservation, memory grows with the data that actually arrives.
        out.try_reserve(want / sample.size_bytes())
            .map_err(cannot)?;
        let chunk = &mut buf[..want]; // want <= buf.len()
        let got = fill(reader, chunk).map_err(|e| {
            ReadError::format(
                source,
                format!(
                    "{what}: {e} after {} of {total} expected bytes",
                    done + e.filled
                ),
            )
        })?;
        if got < want {
            return Err(ReadError::format(
                source,
                format!(
                    "{what} truncated: expected {total} bytes, found {}",
                    done + got
                ),
            ));
        }
        convert(chunk, sample, endian, &mut out);
        done += want;
        progress.advance(done as u64);
    }
    Ok(out)
}

/// Reads the voxels of `region` of a `dims` grid of samples stored row by row from byte `from`
/// of `reader`, seeking past the rest; every other voxel is 0. The caller has checked that the
/// whole payload is present. Progress counts the bytes read.
#[allow(clippy::too_many_arguments)]
pub(crate) fn read_region_samples<R: Read + Seek>(
    source: &Path,
    what: &str,
    reader: &mut R,
    from: u64,
    dims: [usize; 3],
    region: &super::Region,
    sample: Sample,
    endian: Endian,
    progress: &dyn Progress,
) -> Result<Vec<f32>, ReadError> {
    let count = voxel_count(source, "dims", &dims)?;
    let mut out = Vec::new();
    // Zeroed memory (calloc): pages outside the region are never touched.
    out.try_reserve_exact(count)
        .map_err(|e| ReadError::format(source, format!("cannot allocate {count} voxels: {e}")))?;
    out.resize(count, 0f32);
    let r = region.clip(dims);
    if r.is_empty() {
        return Ok(out);
    }
    let size = sample.size_bytes();
    let [nx, ny, _] = dims;
    // Runs of consecutive voxels: whole slices when the region spans x and y, rows spanning x,
    // else one row segment at a time.
    let full_x = r.start[0] == 0 && r.end[0] == nx;
    let full_y = full_x && r.start[1] == 0 && r.end[1] == ny;
    let mut runs: Vec<(usize, usize)> = Vec::new(); // (first voxel index, voxels)
    if full_y {
        runs.push((r.start[2] * nx * ny, (r.end[2] - r.start[2]) * nx * ny));
    } else {
        for z in r.start[2]..r.end[2] {
            if full_x {
                runs.push(((z * ny + r.start[1]) * nx, (r.end[1] - r.start[1]) * nx));
            } else {
                for y in r.start[1]..r.end[1] {
                    runs.push(((z * ny + y) * nx + r.start[0], r.end[0] - r.start[0]));
                }
            }
        }
    }
    let total: usize = runs.iter().map(|r| r.1 * size).sum();
    let name = source.file_name().unwrap_or_default().to_string_lossy();
    progress.start_bytes(&format!("reading {name} (part)"), total as u64);
    let mut buf = vec![0u8; read_bytes_per_step().min(total)];
    let mut converted = Vec::with_capacity(buf.len() / size);
    let mut done = 0usize;
    let mut at: Option<u64> = None;
    for (first, n) in runs {
        let offset = from + (first * size) as u64;
        match at {
            Some(pos) if pos == offset => {}
            // A short gap is read through rather than sought past (a seek drops the buffer).
            Some(pos) if offset > pos && offset - pos <= 1 << 16 => {
                skip_bytes(reader, offset - pos).map_err(|e| ReadError::io(source, e))?;
            }
            _ => {
                reader
                    .seek(SeekFrom::Start(offset))
                    .map_err(|e| ReadError::io(source, e))?;
            }
        }
        let mut k = 0;
        while k < n {
            let m = (n - k).min(buf.len() / size);
            let chunk = &mut buf[..m * size];
            let got = fill(reader, chunk).map_err(|e| {
                ReadError::format(
                    source,
                    format!("{what}: {e} at byte {offset} + {}", k * size),
                )
            })?;
            if got < chunk.len() {
                return Err(ReadError::format(
                    source,
                    format!("{what} truncated at byte {}", offset + got as u64),
                ));
            }
            converted.clear();
            convert(chunk, sample, endian, &mut converted);
            out[first + k..first + k + m].copy_from_slice(&converted);
            k += m;
            done += m * size;
            progress.advance(done as u64);
        }
        at = Some(offset + (n * size) as u64);
    }
    progress.finish();
    Ok(out)
}

struct FillError {
    filled: usize,
    error: io::Error,
}

impl std::fmt::Display for FillError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.error.fmt(f)
    }
}

/// Reads until `buf` is full or the input ends; returns the bytes read.
fn fill(reader: &mut dyn Read, buf: &mut [u8]) -> Result<usize, FillError> {
    let mut filled = 0;
    while filled < buf.len() {
        match reader.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(error) => return Err(FillError { filled, error }),
        }
    }
    Ok(filled)
}

/// Skips `n` bytes of `reader`; returns how many there were (fewer at the end of the input).
pub(crate) fn skip_bytes(reader: &mut dyn Read, n: u64) -> io::Result<u64> {
    io::copy(&mut reader.take(n), &mut io::sink())
}

/// A decoder for zlib or gzip data, told apart by their magic bytes (MetaIO writes zlib, NRRD
/// gzip, and a few tools swap them).
pub(crate) fn inflater<'a, R: BufRead + 'a>(mut reader: R) -> io::Result<Box<dyn Read + 'a>> {
    let head = reader.fill_buf()?;
    if head.starts_with(&[0x1f, 0x8b]) {
        Ok(Box::new(flate2::bufread::MultiGzDecoder::new(reader)))
    } else {
        Ok(Box::new(flate2::bufread::ZlibDecoder::new(reader)))
    }
}

/// One header line (without its line ending), at most `max` bytes; None at the end of input.
pub(crate) fn read_line(
    path: &Path,
    reader: &mut BufReader<File>,
    max: u64,
    consumed: &mut u64,
) -> Result<Option<Vec<u8>>, ReadError> {
    let mut line = Vec::new();
    let n = reader
        .by_ref()
        .take(max)
        .read_until(b'\n', &mut line)
        .map_err(|e| ReadError::io(path, e))?;
    if n == 0 {
        return Ok(None);
    }
    *consumed += n as u64;
    if line.last() != Some(&b'\n') && n as u64 == max {
        return Err(ReadError::format(
            path,
            format!("header line longer than {max} bytes (not a header?)"),
        ));
    }
    while matches!(line.last(), Some(b'\n' | b'\r')) {
        line.pop();
    }
    Ok(Some(line))
}

/// Checks spacings: positive and finite.
pub(crate) fn check_spacing(path: &Path, field: &str, spacing_mm: &[f64]) -> Result<(), ReadError> {
    for (axis, s) in spacing_mm.iter().enumerate() {
        if !(s.is_finite() && *s > 0.0) {
            return Err(ReadError::field(
                path,
                field,
                format!("axis {axis} spacing {s} must be positive and finite"),
            ));
        }
    }
    Ok(())
}

/// The product of `dims`, checked.
pub(crate) fn voxel_count(path: &Path, field: &str, dims: &[usize]) -> Result<usize, ReadError> {
    dims.iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| {
            ReadError::field(path, field, format!("{dims:?}: the voxel count overflows"))
        })
}

fn det(c: &[Vec3; 3]) -> f64 {
    c[0][0] * (c[1][1] * c[2][2] - c[1][2] * c[2][1])
        - c[1][0] * (c[0][1] * c[2][2] - c[0][2] * c[2][1])
        + c[2][0] * (c[0][1] * c[1][2] - c[0][2] * c[1][1])
}

pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Splits index-axis vectors (world steps, `columns[k]` for axis k) into unit directions, as
/// [`Volume::direction`] holds them (columns), and their lengths. Zero, non-finite or nearly
/// dependent axes are errors naming `field`.
pub(crate) fn split_columns(
    path: &Path,
    field: &str,
    columns: [Vec3; 3],
) -> Result<([[f64; 3]; 3], [f64; 3]), ReadError> {
    let mut unit = [[0.0; 3]; 3];
    let mut length = [0.0; 3];
    for (k, c) in columns.iter().enumerate() {
        let n = c.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(n.is_finite() && n > 0.0) {
            return Err(ReadError::field(
                path,
                field,
                format!("axis {k} direction {c:?} has no usable length"),
            ));
        }
        length[k] = n;
        unit[k] = c.map(|v| v / n);
    }
    // Unit columns: |det| is 1 when orthogonal and near 0 when two axes (almost) coincide.
    if det(&unit).abs() < 1e-6 {
        return Err(ReadError::field(
            path,
            field,
            format!("directions {columns:?} are singular (axes not independent)"),
        ));
    }
    let mut direction = [[0.0; 3]; 3];
    for (r, row) in direction.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = unit[c][r];
        }
    }
    Ok((direction, length))
}

/// The columns of a direction matrix (axis k's world direction at `[k]`).
pub(crate) fn columns_of(direction: &[[f64; 3]; 3]) -> [Vec3; 3] {
    let mut c = [[0.0; 3]; 3];
    for (k, col) in c.iter_mut().enumerate() {
        *col = [direction[0][k], direction[1][k], direction[2][k]];
    }
    c
}

/// [`Volume::new`] with its errors named after `path`. Readers keep stored values as they are;
/// CT formats hold Hounsfield units.
pub(crate) fn volume(
    path: &Path,
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    origin_mm: Vec3,
    direction: [[f64; 3]; 3],
    data: Vec<f32>,
) -> Result<Volume, ReadError> {
    Volume::new(
        dims,
        spacing_mm,
        origin_mm,
        direction,
        Units::Hounsfield,
        data,
    )
    .map_err(|e| {
        let VolumeError::Field { field, message } = e;
        ReadError::field(path, field, message)
    })
}

/// Writes `data` as little-endian `f32`, converting a chunk at a time.
pub(crate) fn write_f32_le(w: &mut dyn Write, data: &[f32]) -> io::Result<()> {
    let mut buf = Vec::with_capacity(CHUNK_BYTES);
    for chunk in data.chunks(CHUNK_BYTES / 4) {
        buf.clear();
        buf.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
        w.write_all(&buf)?;
    }
    Ok(())
}
