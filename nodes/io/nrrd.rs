//! NRRD (`.nrrd` with attached data, `.nhdr` with a `data file`): reader and writer.
//!
//! The header is a `NRRD000X` magic line, then `field: value` lines (`#` comments and
//! `key:=value` pairs are skipped) up to a blank line, after which attached data follows.
//! `space directions` are index-axis steps in world mm in the named `space`; RAS and LAS are
//! converted to LPS. Frames with no anatomical meaning (`scanner-xyz`, `3D-right-handed`,
//! none) are taken as LPS, as ITK does.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use flate2::Compression;
use flate2::write::GzEncoder;

use super::raw::{self, Endian, Sample};
use super::{Progress, ReadError};
use crate::geometry::Vec3;
use crate::output::WriteError;
use crate::volume::Volume;

/// Header lines are short; a longer one means the file is not a NRRD header.
const MAX_LINE_BYTES: u64 = 1 << 20;

/// Field names compare with case and spaces ignored, so `data file` and `datafile` (older
/// NRRD) are one field.
fn normalise(key: &str) -> String {
    key.chars()
        .filter(|c| !c.is_whitespace())
        .flat_map(char::to_lowercase)
        .collect()
}

struct Header<'a> {
    path: &'a Path,
    /// (normalised name, name as written, value).
    fields: Vec<(String, String, String)>,
    /// Where the header ends (the first byte of attached data).
    end: u64,
}

impl Header<'_> {
    /// The field (name as written, value); `names` are normalised.
    fn get(&self, names: &[&str]) -> Option<(&str, &str)> {
        names.iter().find_map(|n| {
            self.fields
                .iter()
                .find(|(k, _, _)| k == n)
                .map(|(_, k, v)| (k.as_str(), v.as_str()))
        })
    }

    fn required(&self, name: &str) -> Result<(&str, &str), ReadError> {
        self.get(&[&normalise(name)])
            .ok_or_else(|| ReadError::field(self.path, name, "missing (required)"))
    }

    fn error(&self, field: &str, message: impl Into<String>) -> ReadError {
        ReadError::field(self.path, field, message)
    }

    /// Whitespace-separated words, exactly `n` of them.
    fn words<'v>(&self, key: &str, value: &'v str, n: usize) -> Result<Vec<&'v str>, ReadError> {
        let words: Vec<&str> = value.split_whitespace().collect();
        if words.len() != n {
            return Err(self.error(
                key,
                format!(
                    "`{value}` has {} entries; dimension {n} needs {n}",
                    words.len()
                ),
            ));
        }
        Ok(words)
    }

    fn integer(&self, name: &str) -> Result<Option<(&str, i64)>, ReadError> {
        let Some((key, value)) = self.get(&[&normalise(name)]) else {
            return Ok(None);
        };
        value
            .parse::<i64>()
            .map(|v| Some((key, v)))
            .map_err(|_| self.error(key, format!("`{value}` is not an integer")))
    }
}

fn read_header<'a>(path: &'a Path, reader: &mut BufReader<File>) -> Result<Header<'a>, ReadError> {
    let mut header = Header {
        path,
        fields: Vec::new(),
        end: 0,
    };
    let magic = raw::read_line(path, reader, MAX_LINE_BYTES, &mut header.end)?.unwrap_or_default();
    let is_magic = magic.len() == 8
        && magic.starts_with(b"NRRD000")
        && magic.last().is_some_and(u8::is_ascii_digit);
    if !is_magic {
        let shown: String = String::from_utf8_lossy(&magic).chars().take(40).collect();
        return Err(ReadError::format(
            path,
            format!("not a NRRD file: first line `{shown}` is not `NRRD000X`"),
        ));
    }
    let mut number = 1usize;
    while let Some(line) = raw::read_line(path, reader, MAX_LINE_BYTES, &mut header.end)? {
        number += 1;
        let text = std::str::from_utf8(&line)
            .map_err(|_| ReadError::format(path, format!("header line {number} is not text")))?;
        // A blank line ends the header; attached data starts on the next byte.
        if text.is_empty() {
            break;
        }
        if text.starts_with('#') {
            continue;
        }
        let Some((key, value)) = text.split_once(':') else {
            return Err(ReadError::format(
                path,
                format!("header line {number} `{text}` is not `field: value`"),
            ));
        };
        // `key:=value` pairs carry tool metadata that does not change the geometry.
        if value.starts_with('=') {
            continue;
        }
        header.fields.push((
            normalise(key),
            key.trim().to_string(),
            value.trim().to_string(),
        ));
    }
    Ok(header)
}

fn sample_type(h: &Header, key: &str, value: &str) -> Result<Sample, ReadError> {
    let spelled = value.split_whitespace().collect::<Vec<_>>().join(" ");
    Ok(match spelled.as_str() {
        "signed char" | "int8" | "int8_t" => Sample::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => Sample::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            Sample::I16
        }
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => Sample::U16,
        "int" | "signed int" | "int32" | "int32_t" => Sample::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => Sample::U32,
        "float" => Sample::F32,
        "double" => Sample::F64,
        _ => {
            return Err(h.error(
                key,
                format!(
                    "`{value}` is not supported (drr reads 8-, 16- and 32-bit integers, \
                     float and double)"
                ),
            ));
        }
    })
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Raw,
    Gzip,
    Text,
}

/// The world frame of `space`: per-axis signs that take it to LPS.
fn space_signs(h: &Header, key: &str, value: &str) -> Result<[f64; 3], ReadError> {
    Ok(match value.to_ascii_lowercase().as_str() {
        "left-posterior-superior" | "lps" | "scanner-xyz" | "3d-right-handed" => [1.0, 1.0, 1.0],
        "right-anterior-superior" | "ras" => [-1.0, -1.0, 1.0],
        "left-anterior-superior" | "las" => [1.0, -1.0, 1.0],
        _ => {
            return Err(h.error(
                key,
                format!(
                    "`{value}` is not supported (drr reads the 3-D spaces left-posterior-superior, \
                     right-anterior-superior, left-anterior-superior, scanner-xyz, 3D-right-handed)"
                ),
            ));
        }
    })
}

/// `(x,y,z)` vectors and `none`s, as in `space directions` and `space origin`.
fn vectors(h: &Header, key: &str, value: &str) -> Result<Vec<Option<Vec<f64>>>, ReadError> {
    let bad = |what: &str| h.error(key, format!("`{value}`: {what}"));
    let mut out = Vec::new();
    let mut rest = value.trim_start();
    while !rest.is_empty() {
        if let Some(inner) = rest.strip_prefix('(') {
            let (inside, after) = inner
                .split_once(')')
                .ok_or_else(|| bad("a vector is missing its `)`"))?;
            let v = inside
                .split(',')
                .map(|t| {
                    t.trim()
                        .parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| bad(&format!("`{}` is not a finite number", t.trim())))
                })
                .collect::<Result<Vec<_>, _>>()?;
            out.push(Some(v));
            rest = after.trim_start();
        } else {
            let (word, after) = rest.split_once(char::is_whitespace).unwrap_or((rest, ""));
            if word != "none" {
                return Err(bad(&format!("`{word}` is neither `(x,y,z)` nor `none`")));
            }
            out.push(None);
            rest = after.trim_start();
        }
    }
    Ok(out)
}

fn vec3(h: &Header, key: &str, v: &[f64]) -> Result<Vec3, ReadError> {
    match v {
        [x, y, z] => Ok([*x, *y, *z]),
        _ => Err(h.error(
            key,
            format!("vector {v:?} has {} components; the space has 3", v.len()),
        )),
    }
}

/// Reads a NRRD volume (`.nrrd`, or `.nhdr` with its data file).
pub fn read(path: &Path, progress: &dyn Progress) -> Result<Volume, ReadError> {
    read_region(path, progress, None).map(|(v, _)| v)
}

/// As [`read`]; with a region, raw-encoded data is read only inside it (the other voxels are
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

    let (key, value) = h.required("dimension")?;
    let dimension = value
        .parse::<usize>()
        .ok()
        .filter(|d| (1..=16).contains(d))
        .ok_or_else(|| h.error(key, format!("`{value}` is not a dimension (1 to 16)")))?;
    let (sizes_key, value) = h.required("sizes")?;
    let sizes = h
        .words(sizes_key, value, dimension)?
        .into_iter()
        .map(|t| {
            t.parse::<usize>().ok().filter(|&s| s > 0).ok_or_else(|| {
                h.error(
                    sizes_key,
                    format!("`{value}`: `{t}` is not a positive integer"),
                )
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    // Kinds first: a leading vector or colour axis deserves that reason, not "dimension 4".
    if let Some((key, value)) = h.get(&["kinds"]) {
        for (axis, kind) in h.words(key, value, dimension)?.into_iter().enumerate() {
            if !matches!(kind, "domain" | "space" | "???") {
                return Err(h.error(
                    key,
                    format!(
                        "axis {axis} is `{kind}`, not spatial: drr reads scalar volumes, \
                         every axis `domain` or `space`"
                    ),
                ));
            }
        }
    }
    if !(2..=3).contains(&dimension) {
        return Err(h.error(
            "dimension",
            format!("{dimension}: drr reads 3-D scalar volumes (or 2-D, as one slice)"),
        ));
    }

    let (key, value) = h.required("type")?;
    let sample = sample_type(&h, key, value)?;
    let (encoding_key, value) = h.required("encoding")?;
    let encoding = match value.to_ascii_lowercase().as_str() {
        "raw" => Encoding::Raw,
        "gzip" | "gz" => Encoding::Gzip,
        "text" | "txt" | "ascii" => Encoding::Text,
        _ => {
            return Err(h.error(
                encoding_key,
                format!("`{value}` is not supported (drr reads raw, gzip and text)"),
            ));
        }
    };
    let endian = match h.get(&["endian"]) {
        Some((_, v)) if v.eq_ignore_ascii_case("little") => Endian::Little,
        Some((_, v)) if v.eq_ignore_ascii_case("big") => Endian::Big,
        Some((key, v)) => return Err(h.error(key, format!("`{v}` is not little or big"))),
        None if sample.size_bytes() > 1 && encoding != Encoding::Text => {
            return Err(h.error("endian", "missing (required for multi-byte binary data)"));
        }
        None => Endian::Little,
    };

    let signs = match (h.get(&["space"]), h.get(&["spacedimension"])) {
        (Some((key, value)), _) => space_signs(&h, key, value)?,
        (None, Some((_, "3"))) | (None, None) => [1.0, 1.0, 1.0],
        (None, Some((key, value))) => {
            return Err(h.error(key, format!("`{value}`: drr reads 3-D spaces")));
        }
    };
    let to_lps = |v: Vec3| [v[0] * signs[0], v[1] * signs[1], v[2] * signs[2]];
    let origin = match h.get(&["spaceorigin"]) {
        Some((key, value)) => match vectors(&h, key, value)?.as_slice() {
            [Some(v)] => Some(to_lps(vec3(&h, key, v)?)),
            _ => return Err(h.error(key, format!("`{value}` is not one `(x,y,z)`"))),
        },
        None => None,
    };
    if let Some((key, value)) = h.get(&["spaceunits"]) {
        let units = value.split_whitespace().map(|u| u.trim_matches('"'));
        if let Some(u) = units.into_iter().find(|u| !u.is_empty() && *u != "mm") {
            return Err(h.error(
                key,
                format!("`{value}`: unit `{u}` is not supported (mm only)"),
            ));
        }
    }

    let mut dims = [1usize; 3];
    dims[..dimension].copy_from_slice(&sizes);
    let (direction, spacing_mm, origin_mm) = match h.get(&["spacedirections"]) {
        Some((key, value)) => {
            let axes = vectors(&h, key, value)?;
            if axes.len() != dimension {
                return Err(h.error(
                    key,
                    format!(
                        "`{value}` has {} entries; dimension {dimension} needs {dimension}",
                        axes.len()
                    ),
                ));
            }
            let mut columns = [[0.0; 3]; 3];
            for (k, axis) in axes.iter().enumerate() {
                let v = axis.as_ref().ok_or_else(|| {
                    h.error(
                        key,
                        format!("axis {k} is `none`, not spatial: drr reads scalar volumes"),
                    )
                })?;
                columns[k] = to_lps(vec3(&h, key, v)?);
            }
            if dimension == 2 {
                // One slice: the third axis along the normal, 1 mm.
                let n = raw::cross(columns[0], columns[1]);
                let len = n.iter().map(|v| v * v).sum::<f64>().sqrt();
                columns[2] = n.map(|v| v / len);
            }
            let (direction, spacing) = raw::split_columns(path, key, columns)?;
            (direction, spacing, origin.unwrap_or([0.0; 3]))
        }
        None => {
            let mut spacing = [1.0; 3];
            if let Some((key, value)) = h.get(&["spacings"]) {
                for (k, t) in h.words(key, value, dimension)?.into_iter().enumerate() {
                    spacing[k] = t
                        .parse::<f64>()
                        .map_err(|_| h.error(key, format!("`{value}`: `{t}` is not a number")))?;
                }
                raw::check_spacing(path, key, &spacing)?;
            }
            let mut min = [0.0; 3];
            if let Some((key, value)) = h.get(&["axismins"]) {
                for (k, t) in h.words(key, value, dimension)?.into_iter().enumerate() {
                    let m = t
                        .parse::<f64>()
                        .map_err(|_| h.error(key, format!("`{value}`: `{t}` is not a number")))?;
                    min[k] = if m.is_finite() { m } else { 0.0 };
                }
            }
            // Cell-centred axes start half a sample past their min.
            if let Some((key, value)) = h.get(&["centers", "centerings"]) {
                for (k, c) in h.words(key, value, dimension)?.into_iter().enumerate() {
                    if c == "cell" {
                        min[k] += spacing[k] / 2.0;
                    }
                }
            }
            (Volume::identity_direction(), spacing, origin.unwrap_or(min))
        }
    };

    let count = raw::voxel_count(path, sizes_key, &dims)?;
    let total = raw::payload_bytes(path, sizes_key, count, sample)?;
    let line_skip = match h.integer("line skip")? {
        Some((key, n)) => u64::try_from(n).map_err(|_| h.error(key, format!("{n} is negative")))?,
        None => 0,
    };
    let byte_skip = match h.integer("byte skip")? {
        Some((key, n)) if n < -1 || (n == -1 && encoding != Encoding::Raw) => {
            return Err(h.error(
                key,
                format!("{n}: expected a byte count, or -1 (data at the end) with raw encoding"),
            ));
        }
        Some((_, n)) => n,
        None => 0,
    };
    // Only raw data can be sought: other encodings are read whole.
    let region = region.filter(|r| encoding == Encoding::Raw && **r != super::Region::all(dims));
    let payload = Payload {
        header_path: path,
        encoding,
        line_skip,
        byte_skip,
        total,
        count,
        sample,
        endian,
        dims,
        region,
    };
    let data = match h.get(&["datafile"]) {
        None => payload.read(path, reader, file_len, h.end, progress)?,
        Some((key, value)) => {
            let words: Vec<&str> = value.split_whitespace().collect();
            if value.starts_with("LIST") || value.contains('%') || words.len() != 1 {
                return Err(h.error(
                    key,
                    format!(
                        "`{value}`: file lists and patterns are not supported (one data file only)"
                    ),
                ));
            }
            let p = Path::new(value);
            let data_path: PathBuf = match path.parent() {
                Some(dir) if p.is_relative() => dir.join(p),
                _ => p.to_path_buf(),
            };
            let file = File::open(&data_path)
                .map_err(|e| h.error(key, format!("data file {}: {e}", data_path.display())))?;
            let len = file
                .metadata()
                .map_err(|e| ReadError::io(&data_path, e))?
                .len();
            payload.read(&data_path, BufReader::new(file), len, 0, progress)?
        }
    };
    Ok((
        raw::volume(path, dims, spacing_mm, origin_mm, direction, data)?,
        region.is_none(),
    ))
}

/// How the voxels are stored.
struct Payload<'a> {
    header_path: &'a Path,
    encoding: Encoding,
    line_skip: u64,
    byte_skip: i64,
    total: usize,
    count: usize,
    sample: Sample,
    endian: Endian,
    dims: [usize; 3],
    /// Read only these voxels (raw encoding).
    region: Option<&'a super::Region>,
}

impl Payload<'_> {
    fn truncated(&self, source: &Path, message: String) -> ReadError {
        let of = if source == self.header_path {
            String::new()
        } else {
            format!(" (data file of {})", self.header_path.display())
        };
        ReadError::format(source, format!("{message}{of}"))
    }

    /// Reads from `source` (`len` bytes long), whose data (before any skips) starts at `start`.
    fn read(
        &self,
        source: &Path,
        mut reader: BufReader<File>,
        len: u64,
        start: u64,
        progress: &dyn Progress,
    ) -> Result<Vec<f32>, ReadError> {
        let total = self.total as u64;
        let io = |e: std::io::Error| ReadError::io(source, e);
        if self.byte_skip == -1 {
            // Raw data at the very end of the file; the skips before it do not matter.
            let from = len.checked_sub(total).ok_or_else(|| {
                self.truncated(
                    source,
                    format!(
                        "voxel data truncated: expected {total} bytes (byte skip -1), found {len}"
                    ),
                )
            })?;
            reader.seek(SeekFrom::Start(from)).map_err(io)?;
            return self.raw_samples(source, &mut reader, from, total, progress);
        }
        reader.seek(SeekFrom::Start(start)).map_err(io)?;
        let mut at = start;
        for line in 0..self.line_skip {
            let n = reader.skip_until(b'\n').map_err(io)?;
            if n == 0 {
                return Err(self.truncated(
                    source,
                    format!(
                        "line skip {}: the data ends after {line} lines",
                        self.line_skip
                    ),
                ));
            }
            at += n as u64;
        }
        let skip = self.byte_skip.unsigned_abs();
        match self.encoding {
            Encoding::Raw => {
                let from = at.saturating_add(skip);
                let found = len.saturating_sub(from);
                if found < total {
                    return Err(self.truncated(
                        source,
                        format!("voxel data truncated: expected {total} bytes from byte {from}, found {found}"),
                    ));
                }
                reader.seek(SeekFrom::Start(from)).map_err(io)?;
                self.raw_samples(source, &mut reader, from, found, progress)
            }
            Encoding::Gzip => {
                let mut inflate = raw::inflater(reader).map_err(io)?;
                // Byte skip counts decompressed bytes for compressed encodings (as in teem).
                let skipped = raw::skip_bytes(&mut inflate, skip)
                    .map_err(|e| ReadError::format(source, format!("gzip voxel data: {e}")))?;
                if skipped < skip {
                    return Err(self.truncated(
                        source,
                        format!(
                            "gzip voxel data truncated: byte skip {skip}, found {skipped} bytes"
                        ),
                    ));
                }
                let bound = raw::inflated_bound(len.saturating_sub(at)).saturating_sub(skip);
                self.samples(source, "gzip voxel data", &mut inflate, bound, progress)
            }
            Encoding::Text => {
                raw::skip_bytes(&mut reader, skip).map_err(io)?;
                progress.start(&format!("reading {}", source.display()), len);
                let mut text = String::new();
                let read = reader.read_to_string(&mut text);
                progress.advance(len);
                progress.finish();
                read.map_err(|e| ReadError::format(source, format!("text voxel data: {e}")))?;
                self.parse_text(source, &text)
            }
        }
    }

    /// Raw samples from byte `from` (where `reader` is): the region's, or all.
    fn raw_samples(
        &self,
        source: &Path,
        reader: &mut BufReader<File>,
        from: u64,
        at_most: u64,
        progress: &dyn Progress,
    ) -> Result<Vec<f32>, ReadError> {
        match self.region {
            Some(r) => {
                let (dims, sample, endian) = (self.dims, self.sample, self.endian);
                raw::read_region_samples(
                    source,
                    "voxel data",
                    reader,
                    from,
                    dims,
                    r,
                    sample,
                    endian,
                    progress,
                )
            }
            None => self.samples(source, "voxel data", reader, at_most, progress),
        }
    }

    fn samples(
        &self,
        source: &Path,
        what: &str,
        reader: &mut dyn Read,
        at_most: u64,
        progress: &dyn Progress,
    ) -> Result<Vec<f32>, ReadError> {
        raw::read_samples(
            source,
            what,
            reader,
            self.count,
            at_most,
            self.sample,
            self.endian,
            progress,
        )
    }

    /// Text data: numbers separated by whitespace (or commas).
    fn parse_text(&self, source: &Path, text: &str) -> Result<Vec<f32>, ReadError> {
        let mut out = Vec::with_capacity(self.count.min(text.len()));
        let tokens = text
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty());
        for token in tokens.take(self.count) {
            let bad = || {
                ReadError::format(
                    source,
                    format!(
                        "text voxel data: value {} `{token}` is not a {:?} number",
                        out.len(),
                        self.sample
                    ),
                )
            };
            let v = match (self.sample, self.sample.int_range()) {
                (Sample::F32, _) => token.parse::<f32>().map_err(|_| bad())?,
                (_, None) => token.parse::<f64>().map_err(|_| bad())? as f32,
                (_, Some((lo, hi))) => {
                    let v = token.parse::<i64>().map_err(|_| bad())?;
                    if !(lo..=hi).contains(&v) {
                        return Err(bad());
                    }
                    v as f32
                }
            };
            out.push(v);
        }
        if out.len() < self.count {
            return Err(self.truncated(
                source,
                format!(
                    "text voxel data truncated: expected {} values, found {}",
                    self.count,
                    out.len()
                ),
            ));
        }
        Ok(out)
    }
}

/// `(x,y,z)` with shortest round-trip numbers.
fn vector(v: Vec3) -> String {
    format!("({},{},{})", v[0], v[1], v[2])
}

/// Writes `volume` as a `.nrrd` (attached, `type: float`, little-endian, LPS), gzip-compressed
/// when `compress`, atomically.
pub fn write(path: &Path, volume: &Volume, compress: bool) -> Result<(), WriteError> {
    let columns = raw::columns_of(&volume.direction);
    let steps: Vec<String> = columns
        .iter()
        .zip(volume.spacing_mm)
        .map(|(c, s)| vector(c.map(|v| v * s)))
        .collect();
    let [x, y, z] = volume.dims;
    let header = format!(
        "NRRD0004\n\
         # Complete NRRD file format specification at:\n\
         # http://teem.sourceforge.net/nrrd/format.html\n\
         type: float\n\
         dimension: 3\n\
         space: left-posterior-superior\n\
         sizes: {x} {y} {z}\n\
         space directions: {}\n\
         kinds: domain domain domain\n\
         endian: little\n\
         encoding: {}\n\
         space origin: {}\n\n",
        steps.join(" "),
        if compress { "gzip" } else { "raw" },
        vector(volume.origin_mm),
    );
    crate::output::write_atomic_with(path, |w: &mut dyn Write| {
        w.write_all(header.as_bytes())?;
        if compress {
            let mut gz = GzEncoder::new(w, Compression::default());
            raw::write_f32_le(&mut gz, &volume.data)?;
            gz.finish().map(|_| ())
        } else {
            raw::write_f32_le(w, &volume.data)
        }
    })
}
