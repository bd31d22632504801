//! MetaImage (ITK's `.mha` / `.mhd`): reader and writer.
//!
//! The header is `Key = Value` lines ending with `ElementDataFile`; with `LOCAL` the voxels
//! follow in the same file, otherwise they are in the named file, relative to the header's
//! directory. MetaImage worlds are ITK's, LPS, so no frame conversion is needed;
//! `AnatomicalOrientation` only describes the direction matrix and is not read.
//!
//! `TransformMatrix` holds the direction matrix as ITK's MetaImageIO stores it: the numbers
//! `n*k .. n*k+n` are the world direction of index axis k (a column of [`Volume::direction`]).

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use flate2::Compression;
use flate2::write::ZlibEncoder;

use super::raw::{self, Endian, Sample};
use super::{Progress, ReadError};
use crate::output::WriteError;
use crate::volume::Volume;

/// Header lines are short; a longer one means the file is not a MetaImage header.
const MAX_LINE_BYTES: u64 = 64 * 1024;

/// The header's fields in file order, keys as spelled in the file.
struct Header<'a> {
    path: &'a Path,
    fields: Vec<(String, String)>,
    /// Where the header ends (the first voxel byte of a `LOCAL` file).
    end: u64,
}

impl Header<'_> {
    /// The first of `names` present (keys compare case-insensitively): the key as the file
    /// spells it, and its value.
    fn get(&self, names: &[&str]) -> Option<(&str, &str)> {
        names.iter().find_map(|n| {
            self.fields
                .iter()
                .find(|(k, _)| k.eq_ignore_ascii_case(n))
                .map(|(k, v)| (k.as_str(), v.as_str()))
        })
    }

    fn required(&self, names: &[&str]) -> Result<(&str, &str), ReadError> {
        self.get(names).ok_or_else(|| {
            let name = names.first().copied().unwrap_or_default();
            ReadError::field(self.path, name, "missing (required)")
        })
    }

    /// `n` numbers (`n` is implied by `NDims`).
    fn numbers(&self, key: &str, value: &str, n: usize) -> Result<Vec<f64>, ReadError> {
        let numbers = value
            .split_whitespace()
            .map(|t| {
                t.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        ReadError::field(
                            self.path,
                            key,
                            format!("`{value}`: `{t}` is not a finite number"),
                        )
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        if numbers.len() != n {
            return Err(ReadError::field(
                self.path,
                key,
                format!("`{value}` has {} numbers; {n} expected", numbers.len()),
            ));
        }
        Ok(numbers)
    }

    fn boolean(&self, names: &[&str]) -> Result<Option<bool>, ReadError> {
        let Some((key, value)) = self.get(names) else {
            return Ok(None);
        };
        match value.to_ascii_lowercase().as_str() {
            "true" | "t" | "1" => Ok(Some(true)),
            "false" | "f" | "0" => Ok(Some(false)),
            _ => Err(ReadError::field(
                self.path,
                key,
                format!("`{value}` is not True or False"),
            )),
        }
    }

    fn integer(&self, names: &[&str]) -> Result<Option<(&str, i64)>, ReadError> {
        let Some((key, value)) = self.get(names) else {
            return Ok(None);
        };
        value
            .parse::<i64>()
            .map(|v| Some((key, v)))
            .map_err(|_| ReadError::field(self.path, key, format!("`{value}` is not an integer")))
    }
}

fn read_header<'a>(path: &'a Path, reader: &mut BufReader<File>) -> Result<Header<'a>, ReadError> {
    let mut header = Header {
        path,
        fields: Vec::new(),
        end: 0,
    };
    let mut number = 0usize;
    while let Some(line) = raw::read_line(path, reader, MAX_LINE_BYTES, &mut header.end)? {
        number += 1;
        let text = std::str::from_utf8(&line).map_err(|_| {
            ReadError::format(
                path,
                format!("header line {number} is not text (not a MetaImage file?)"),
            )
        })?;
        if text.trim().is_empty() {
            continue;
        }
        let Some((key, value)) = text.split_once('=') else {
            return Err(ReadError::format(
                path,
                format!(
                    "header line {number} `{text}` is not `Key = Value` (not a MetaImage file?)"
                ),
            ));
        };
        let key = key.trim().to_string();
        let last = key.eq_ignore_ascii_case("ElementDataFile");
        header.fields.push((key, value.trim().to_string()));
        // MetaIO ends the header at ElementDataFile; LOCAL voxels start on the next byte.
        if last {
            return Ok(header);
        }
    }
    if header.fields.is_empty() {
        return Err(ReadError::format(path, "empty file (not a MetaImage file)"));
    }
    Err(ReadError::field(
        path,
        "ElementDataFile",
        "missing (required; it ends the header)",
    ))
}

fn element_type(path: &Path, key: &str, value: &str) -> Result<Sample, ReadError> {
    Ok(match value {
        "MET_CHAR" => Sample::I8,
        "MET_UCHAR" => Sample::U8,
        "MET_SHORT" => Sample::I16,
        "MET_USHORT" => Sample::U16,
        "MET_INT" => Sample::I32,
        "MET_UINT" => Sample::U32,
        "MET_FLOAT" => Sample::F32,
        "MET_DOUBLE" => Sample::F64,
        _ => {
            return Err(ReadError::field(
                path,
                key,
                format!(
                    "`{value}` is not supported (drr reads MET_CHAR, MET_UCHAR, MET_SHORT, \
                     MET_USHORT, MET_INT, MET_UINT, MET_FLOAT and MET_DOUBLE scalars)"
                ),
            ));
        }
    })
}

/// Where the voxels are.
enum DataFile {
    Local,
    Detached(PathBuf),
}

/// Reads a MetaImage volume (`.mha`, or `.mhd` with its data file).
pub fn read(path: &Path, progress: &dyn Progress) -> Result<Volume, ReadError> {
    read_region(path, progress, None).map(|(v, _)| v)
}

/// As [`read`]; with a region, uncompressed data is read only inside it (the other voxels are
/// 0). Returns whether every voxel was read.
pub fn read_region(
    path: &Path,
    progress: &dyn Progress,
    region: Option<&super::Region>,
) -> Result<(Volume, bool), ReadError> {
    let file = File::open(path).map_err(|e| ReadError::io(path, e))?;
    let file_len = file.metadata().map_err(|e| ReadError::io(path, e))?.len();
    let mut reader = BufReader::new(file);
    let h = read_header(path, &mut reader)?;

    if let Some((key, value)) = h.get(&["ObjectType"]) {
        if !value.eq_ignore_ascii_case("Image") {
            return Err(ReadError::field(
                path,
                key,
                format!("`{value}`: drr reads Image objects only"),
            ));
        }
    }
    let (key, value) = h.required(&["NDims"])?;
    let ndims = match value.parse::<usize>() {
        Ok(n @ (2 | 3)) => n,
        _ => {
            return Err(ReadError::field(
                path,
                key,
                format!("`{value}`: drr reads NDims = 3 volumes (or 2, as one slice)"),
            ));
        }
    };

    let (dim_key, value) = h.required(&["DimSize"])?;
    let dims = parse_dims(path, dim_key, value, ndims)?;

    let spacing_mm = match h.get(&["ElementSpacing", "ElementSize"]) {
        Some((key, value)) => {
            let s = h.numbers(key, value, ndims)?;
            raw::check_spacing(path, key, &s)?;
            s
        }
        None => vec![1.0; ndims],
    };
    let origin_mm = match h.get(&["Offset", "Position", "Origin"]) {
        Some((key, value)) => h.numbers(key, value, ndims)?,
        None => vec![0.0; ndims],
    };
    let (matrix_key, matrix) = match h.get(&["TransformMatrix", "Rotation", "Orientation"]) {
        Some((key, value)) => (key, h.numbers(key, value, ndims * ndims)?),
        None => (
            "TransformMatrix",
            (0..ndims * ndims)
                .map(|i| if i % (ndims + 1) == 0 { 1.0 } else { 0.0 })
                .collect(),
        ),
    };

    let (key, value) = h.required(&["ElementType"])?;
    let sample = element_type(path, key, value)?;
    if let Some((key, channels)) = h.integer(&["ElementNumberOfChannels"])? {
        if channels != 1 {
            return Err(ReadError::field(
                path,
                key,
                format!("{channels} channels: drr reads scalar volumes (1 channel) only"),
            ));
        }
    }
    if h.boolean(&["BinaryData"])? == Some(false) {
        return Err(ReadError::field(
            path,
            "BinaryData",
            "`False` (ASCII voxel data) is not supported",
        ));
    }
    let msb = h
        .boolean(&["ElementByteOrderMSB", "BinaryDataByteOrderMSB"])?
        .unwrap_or(false);
    let endian = if msb { Endian::Big } else { Endian::Little };
    let compressed = h.boolean(&["CompressedData"])?.unwrap_or(false);
    let compressed_size = match h.integer(&["CompressedDataSize"])? {
        Some((key, n)) => Some(
            u64::try_from(n)
                .map_err(|_| ReadError::field(path, key, format!("{n} is negative")))?,
        ),
        None => None,
    };
    let header_size = h.integer(&["HeaderSize"])?;
    if let Some((key, n)) = header_size {
        if n < -1 || (n == -1 && compressed) {
            return Err(ReadError::field(
                path,
                key,
                format!(
                    "{n}: expected a byte count, or -1 (data at the end) for uncompressed data"
                ),
            ));
        }
    }
    let (data_key, value) = h.required(&["ElementDataFile"])?;
    let data_file = if value.eq_ignore_ascii_case("LOCAL") {
        DataFile::Local
    } else if value.starts_with("LIST") || value.contains('%') || value.is_empty() {
        return Err(ReadError::field(
            path,
            data_key,
            format!(
                "`{value}`: slice lists and file patterns are not supported (one data file only)"
            ),
        ));
    } else {
        let p = Path::new(value);
        DataFile::Detached(match path.parent() {
            Some(dir) if p.is_relative() => dir.join(p),
            _ => p.to_path_buf(),
        })
    };

    // Embed a 2-D image as one slice of a 3-D volume (k along the normal, 1 mm).
    let (dims3, mut spacing3, origin3, columns) = if ndims == 3 {
        let col = |k: usize| [matrix[3 * k], matrix[3 * k + 1], matrix[3 * k + 2]];
        (
            [dims[0], dims[1], dims[2]],
            [spacing_mm[0], spacing_mm[1], spacing_mm[2]],
            [origin_mm[0], origin_mm[1], origin_mm[2]],
            [col(0), col(1), col(2)],
        )
    } else {
        (
            [dims[0], dims[1], 1],
            [spacing_mm[0], spacing_mm[1], 1.0],
            [origin_mm[0], origin_mm[1], 0.0],
            [
                [matrix[0], matrix[1], 0.0],
                [matrix[2], matrix[3], 0.0],
                [0.0, 0.0, 1.0],
            ],
        )
    };
    let (direction, lengths) = raw::split_columns(path, matrix_key, columns)?;
    // Non-unit columns scale the grid in ITK; keep that geometry with unit directions.
    for (s, l) in spacing3.iter_mut().zip(lengths) {
        *s *= l;
    }

    let count = raw::voxel_count(path, dim_key, &dims3)?;
    let total = raw::payload_bytes(path, dim_key, count, sample)?;
    // Compressed data cannot be sought: read whole.
    let region = region.filter(|r| !compressed && **r != super::Region::all(dims3));
    let payload = Payload {
        header_path: path,
        header_size: header_size.map(|(_, n)| n),
        compressed,
        compressed_size,
        total,
        count,
        sample,
        endian,
        dims: dims3,
        region,
    };
    let data = match data_file {
        DataFile::Local => payload.read(path, reader, file_len, h.end, progress)?,
        DataFile::Detached(data_path) => {
            let file = File::open(&data_path).map_err(|e| {
                ReadError::field(
                    path,
                    data_key,
                    format!("data file {}: {e}", data_path.display()),
                )
            })?;
            let len = file
                .metadata()
                .map_err(|e| ReadError::io(&data_path, e))?
                .len();
            payload.read(&data_path, BufReader::new(file), len, 0, progress)?
        }
    };
    Ok((
        raw::volume(path, dims3, spacing3, origin3, direction, data)?,
        region.is_none(),
    ))
}

fn parse_dims(path: &Path, key: &str, value: &str, ndims: usize) -> Result<Vec<usize>, ReadError> {
    let dims = value
        .split_whitespace()
        .map(|t| {
            t.parse::<usize>().ok().filter(|&d| d > 0).ok_or_else(|| {
                ReadError::field(
                    path,
                    key,
                    format!("`{value}`: `{t}` is not a positive integer"),
                )
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    if dims.len() != ndims {
        return Err(ReadError::field(
            path,
            key,
            format!(
                "`{value}` has {} numbers; NDims = {ndims} needs {ndims}",
                dims.len()
            ),
        ));
    }
    Ok(dims)
}

/// How the voxel bytes are stored.
struct Payload<'a> {
    header_path: &'a Path,
    header_size: Option<i64>,
    compressed: bool,
    compressed_size: Option<u64>,
    total: usize,
    count: usize,
    sample: Sample,
    endian: Endian,
    dims: [usize; 3],
    /// Read only these voxels (uncompressed data).
    region: Option<&'a super::Region>,
}

impl Payload<'_> {
    /// Reads from `source` (`len` bytes long), whose voxels start at `start` unless
    /// `HeaderSize` says otherwise.
    fn read(
        &self,
        source: &Path,
        mut reader: BufReader<File>,
        len: u64,
        start: u64,
        progress: &dyn Progress,
    ) -> Result<Vec<f32>, ReadError> {
        let total = self.total as u64;
        let truncated = |from: u64, what: &str, expected: u64| {
            let found = len.saturating_sub(from);
            let of = if source == self.header_path {
                String::new()
            } else {
                format!(" (data file of {})", self.header_path.display())
            };
            ReadError::format(
                source,
                format!(
                    "{what} truncated{of}: expected {expected} bytes from byte {from}, found {found}"
                ),
            )
        };
        // As MetaIO: a positive HeaderSize is an absolute offset, -1 puts the data at the end.
        let from = match self.header_size {
            Some(-1) => len
                .checked_sub(total)
                .ok_or_else(|| truncated(0, "voxel data", total))?,
            Some(n) if n > 0 => n.unsigned_abs(),
            _ => start,
        };
        if from > len {
            return Err(truncated(from, "voxel data", total));
        }
        reader
            .seek(SeekFrom::Start(from))
            .map_err(|e| ReadError::io(source, e))?;
        let available = len - from;
        if !self.compressed {
            if available < total {
                return Err(truncated(from, "voxel data", total));
            }
            if let Some(r) = self.region {
                let (dims, sample, endian) = (self.dims, self.sample, self.endian);
                return raw::read_region_samples(
                    source,
                    "voxel data",
                    &mut reader,
                    from,
                    dims,
                    r,
                    sample,
                    endian,
                    progress,
                );
            }
            return raw::read_samples(
                source,
                "voxel data",
                &mut reader,
                self.count,
                available,
                self.sample,
                self.endian,
                progress,
            );
        }
        let limit = match self.compressed_size {
            Some(n) if n > available => {
                return Err(truncated(from, "compressed data (CompressedDataSize)", n));
            }
            Some(n) => n,
            None => available,
        };
        let mut inflate =
            raw::inflater(reader.take(limit)).map_err(|e| ReadError::io(source, e))?;
        raw::read_samples(
            source,
            "zlib voxel data",
            &mut inflate,
            self.count,
            raw::inflated_bound(limit),
            self.sample,
            self.endian,
            progress,
        )
    }
}

/// MetaIO's `AnatomicalOrientation` letters for unit directions: the side each index axis
/// runs *from* (the identity in LPS is `RAI`). Informational; ITK does not read it back.
fn orientation_letters(columns: &[[f64; 3]; 3]) -> String {
    let mut used = [false; 3];
    let mut letters = String::new();
    for c in columns {
        let mut best = None;
        for (a, v) in c.iter().enumerate() {
            if !used[a] && best.is_none_or(|(_, b): (usize, f64)| v.abs() > b.abs()) {
                best = Some((a, *v));
            }
        }
        let Some((a, v)) = best else { continue };
        used[a] = true;
        let pair = [('R', 'L'), ('A', 'P'), ('I', 'S')][a];
        letters.push(if v >= 0.0 { pair.0 } else { pair.1 });
    }
    letters
}

fn join(values: impl IntoIterator<Item = impl ToString>) -> String {
    values
        .into_iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(" ")
}

/// Writes `volume` as a `.mha` (`ElementDataFile = LOCAL`, `MET_FLOAT`, little-endian),
/// zlib-compressed when `compress`, atomically.
pub fn write(path: &Path, volume: &Volume, compress: bool) -> Result<(), WriteError> {
    let columns = raw::columns_of(&volume.direction);
    let compressed = if compress {
        let mut z = ZlibEncoder::new(Vec::new(), Compression::default());
        raw::write_f32_le(&mut z, &volume.data)
            .and_then(|()| z.finish())
            .map(Some)
            .map_err(|source| WriteError {
                path: path.to_path_buf(),
                source,
            })?
    } else {
        None
    };
    // `{}` prints f64 in the shortest form that parses back to the same value.
    let mut header = String::new();
    header += "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n";
    match &compressed {
        Some(z) => header += &format!("CompressedData = True\nCompressedDataSize = {}\n", z.len()),
        None => header += "CompressedData = False\n",
    }
    header += &format!("TransformMatrix = {}\n", join(columns.iter().flatten()));
    header += &format!("Offset = {}\n", join(volume.origin_mm));
    header += "CenterOfRotation = 0 0 0\n";
    header += &format!(
        "AnatomicalOrientation = {}\n",
        orientation_letters(&columns)
    );
    header += &format!("ElementSpacing = {}\n", join(volume.spacing_mm));
    header += &format!("DimSize = {}\n", join(volume.dims));
    header += "ElementType = MET_FLOAT\nElementDataFile = LOCAL\n";
    crate::output::write_atomic_with(path, |w: &mut dyn Write| {
        w.write_all(header.as_bytes())?;
        match &compressed {
            Some(z) => w.write_all(z),
            None => raw::write_f32_le(w, &volume.data),
        }
    })
}
