//! Reading 2D images (registration targets): PNG (8/16-bit gray), TIFF (gray, integer or
//! float), PFM (`Pf`), NPY (2D, or 3D with one image) and single-frame DICOM (DX, CR, RT Image).
//! Row 0 of the result is the image's top row in every format (PFM's bottom-to-top rows are
//! turned over), as `drr::output` writes them, so a DRR written and read back is the same image.
//!
//! Intensity convention: a target must be bright where attenuation is high, like a DRR's line
//! integral (the log domain, -ln(I / I0)); the metrics ignore gain and offset, so any scale of
//! a log image works. [`Intensity`] says how the file's values get there:
//!
//! | [`Intensity`] | use for | values |
//! |---|---|---|
//! | `AsStored` | drr's own outputs; radiographs displayed bone-white | unchanged |
//! | `Inverted` | log images bright where the beam got through (bone dark) | negated |
//! | `LinearTransmission` | a raw detector signal, proportional to the transmitted intensity | -ln(v / max) |
//! | `Auto` | DICOM: from its tags (below); other formats: `AsStored` | |
//!
//! DICOM under `Auto`: Pixel Intensity Relationship Sign (0028,1041) +1 says values grow with
//! the beam intensity (bright air), so LOG images are negated and LIN images taken to -ln;
//! -1 says they grow with attenuation (kept as stored, LIN or LOG). Without it,
//! PhotometricInterpretation decides: MONOCHROME1 (low values shown white, so bone has low
//! values) is negated, MONOCHROME2 kept. The Modality LUT (RescaleSlope/Intercept) applies
//! first. A PNG that drr wrote carries its window (`drr:window`): the 16-bit values are mapped
//! back through it, so the values read are those rendered (to 1/65535 of the window).

use std::io::{BufReader, Read};
use std::path::Path;

use dicom_core::value::{PrimitiveValue, Value};
use dicom_dictionary_std::tags;

use crate::io::ReadError;
use crate::render::Image;
use crate::vocab::ImageKind;

/// How the stored values become attenuation-bright (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Intensity {
    AsStored,
    Inverted,
    LinearTransmission,
    Auto,
}

/// A target image as read.
#[derive(Clone, Debug)]
pub struct Image2d {
    pub image: Image,
    /// Pixel pitch (between rows, between columns) in mm, where the file states it (DICOM's
    /// Imager / Image Plane Pixel Spacing). For the detector geometry, not applied here.
    pub pixel_pitch_mm: Option<[f64; 2]>,
    /// What was done to the values, in words (for the user and the result JSON).
    pub convention: String,
}

/// Extensions [`read`] understands (a DICOM file may also have none).
pub const SUPPORTED: &[&str] = &["png", "tif", "tiff", "pfm", "npy", "dcm", "dicom"];

/// Reads `path` (the format by extension; a file without one is tried as DICOM) and applies
/// `intensity`.
pub fn read(path: &Path, intensity: Intensity) -> Result<Image2d, ReadError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let raw = match ext.as_str() {
        "png" => read_png(path)?,
        "tif" | "tiff" => read_tiff(path)?,
        "pfm" => read_pfm(path)?,
        "npy" => read_npy(path)?,
        "dcm" | "dicom" | "" => read_dicom(path)?,
        other => {
            let list: Vec<String> = SUPPORTED.iter().map(|e| format!(".{e}")).collect();
            return Err(ReadError::format(
                path,
                format!(
                    "unsupported image format `.{other}` (supported: {})",
                    list.join(", ")
                ),
            ));
        }
    };
    finish(path, raw, intensity)
}

/// Values as decoded, before the intensity convention.
struct Raw {
    rows: usize,
    cols: usize,
    data: Vec<f32>,
    kind: ImageKind,
    pixel_pitch_mm: Option<[f64; 2]>,
    /// What `Auto` means for this file, and why.
    auto: (Intensity, String),
}

impl Raw {
    fn plain(rows: usize, cols: usize, data: Vec<f32>) -> Raw {
        Raw {
            rows,
            cols,
            data,
            kind: ImageKind::Other,
            pixel_pitch_mm: None,
            auto: (Intensity::AsStored, "as stored".into()),
        }
    }
}

fn finish(path: &Path, raw: Raw, intensity: Intensity) -> Result<Image2d, ReadError> {
    if raw.rows == 0 || raw.cols == 0 {
        return Err(ReadError::format(
            path,
            format!("image is {}x{}: no pixels", raw.rows, raw.cols),
        ));
    }
    if let Some(i) = raw.data.iter().position(|v| !v.is_finite()) {
        return Err(ReadError::format(
            path,
            format!(
                "pixel ({}, {}) is {} (not finite)",
                i / raw.cols,
                i % raw.cols,
                raw.data[i]
            ),
        ));
    }
    let (how, mut convention) = match intensity {
        Intensity::Auto => raw.auto.clone(),
        other => (other, format!("{other:?} (as asked)")),
    };
    let mut data = raw.data;
    let mut kind = raw.kind;
    match how {
        Intensity::AsStored | Intensity::Auto => {}
        Intensity::Inverted => {
            data.iter_mut().for_each(|v| *v = -*v);
            kind = ImageKind::Other;
        }
        Intensity::LinearTransmission => {
            let max = data.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            if max <= 0.0 {
                return Err(ReadError::format(
                    path,
                    format!(
                        "a linear transmission image needs positive values; the largest is {max}"
                    ),
                ));
            }
            // Counts of 0 (a dead pixel, full attenuation) are clamped to the smallest positive
            // value present, so the log stays finite.
            let floor = data
                .iter()
                .copied()
                .filter(|v| *v > 0.0)
                .fold(max, f32::min);
            data.iter_mut()
                .for_each(|v| *v = -((v.max(floor) / max) as f64).ln() as f32);
            kind = ImageKind::LineIntegral;
            convention.push_str("; -ln(v / max)");
        }
    }
    Ok(Image2d {
        image: Image {
            rows: raw.rows,
            cols: raw.cols,
            kind,
            window: None,
            data,
        },
        pixel_pitch_mm: raw.pixel_pitch_mm,
        convention,
    })
}

fn open(path: &Path) -> Result<std::fs::File, ReadError> {
    std::fs::File::open(path).map_err(|e| ReadError::io(path, e))
}

fn read_png(path: &Path) -> Result<Raw, ReadError> {
    let bad = |e: png::DecodingError| ReadError::format(path, format!("cannot decode PNG: {e}"));
    let mut decoder = png::Decoder::new(BufReader::new(open(path)?));
    // Palette and sub-byte gray become 8-bit samples; 16-bit stays 16-bit.
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(bad)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| ReadError::format(path, "PNG too large"))?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(bad)?;
    let (rows, cols) = (info.height as usize, info.width as usize);
    let channels = info.color_type.samples();
    let wide = info.bit_depth == png::BitDepth::Sixteen;
    let sample = |i: usize| -> f32 {
        if wide {
            u16::from_be_bytes([buf[2 * i], buf[2 * i + 1]]) as f32
        } else {
            buf[i] as f32
        }
    };
    let gray_channels = match info.color_type {
        png::ColorType::Grayscale | png::ColorType::GrayscaleAlpha => 1,
        png::ColorType::Rgb | png::ColorType::Rgba => 3,
        other => {
            return Err(ReadError::format(
                path,
                format!("PNG colour type {other:?} is not supported"),
            ));
        }
    };
    let mut data = Vec::with_capacity(rows * cols);
    for p in 0..rows * cols {
        let v = sample(p * channels);
        // A gray image saved as RGB is fine; a colour image is not an X-ray.
        for k in 1..gray_channels {
            if sample(p * channels + k) != v {
                return Err(ReadError::format(
                    path,
                    format!(
                        "colour PNG: pixel ({}, {}) differs between channels; save the X-ray as grayscale",
                        p / cols,
                        p % cols
                    ),
                ));
            }
        }
        data.push(v);
    }
    let mut raw = Raw::plain(rows, cols, data);
    // drr's own PNGs: undo the window, so values read are those rendered.
    let text = |key: &str| {
        reader
            .info()
            .uncompressed_latin1_text
            .iter()
            .find(|c| c.keyword == key)
            .map(|c| c.text.clone())
    };
    if let Some(kind) = text("drr:kind") {
        raw.kind = match kind.as_str() {
            "LineIntegral" => ImageKind::LineIntegral,
            "Transmission" => ImageKind::Transmission,
            "Display16" => ImageKind::Display16,
            _ => ImageKind::Other,
        };
    }
    if let (Some(w), true, false) = (text("drr:window"), wide, raw.kind == ImageKind::Display16) {
        let parts: Vec<f32> = w
            .split_whitespace()
            .filter_map(|t| t.parse().ok())
            .collect();
        if let [lo, hi] = parts[..] {
            let span = if hi > lo { hi - lo } else { 1.0 };
            raw.data
                .iter_mut()
                .for_each(|v| *v = lo + *v / 65535.0 * span);
            raw.auto.1 = format!("as rendered (drr PNG, window [{lo}, {hi}] undone)");
        }
    }
    Ok(raw)
}

fn read_tiff(path: &Path) -> Result<Raw, ReadError> {
    use tiff::decoder::{Decoder, DecodingResult};
    let bad = |e: tiff::TiffError| ReadError::format(path, format!("cannot decode TIFF: {e}"));
    let mut dec = Decoder::new(BufReader::new(open(path)?)).map_err(bad)?;
    let (cols, rows) = dec.dimensions().map_err(bad)?;
    let color = dec.colortype().map_err(bad)?;
    if !matches!(color, tiff::ColorType::Gray(_)) {
        return Err(ReadError::format(
            path,
            format!("TIFF colour type {color:?}: only single-channel (gray) images are X-rays"),
        ));
    }
    let data: Vec<f32> = match dec.read_image().map_err(bad)? {
        DecodingResult::U8(v) => v.into_iter().map(f32::from).collect(),
        DecodingResult::U16(v) => v.into_iter().map(f32::from).collect(),
        DecodingResult::U32(v) => v.into_iter().map(|x| x as f32).collect(),
        DecodingResult::I8(v) => v.into_iter().map(f32::from).collect(),
        DecodingResult::I16(v) => v.into_iter().map(f32::from).collect(),
        DecodingResult::I32(v) => v.into_iter().map(|x| x as f32).collect(),
        DecodingResult::F32(v) => v,
        DecodingResult::F64(v) => v.into_iter().map(|x| x as f32).collect(),
        DecodingResult::F16(v) => v.into_iter().map(f32::from).collect(),
        _ => return Err(ReadError::format(path, "TIFF sample type not supported")),
    };
    let (rows, cols) = (rows as usize, cols as usize);
    if data.len() != rows * cols {
        return Err(ReadError::format(
            path,
            format!("TIFF holds {} samples for {rows}x{cols} pixels", data.len()),
        ));
    }
    Ok(Raw::plain(rows, cols, data))
}

/// Splits off `n` whitespace-separated header tokens (PFM), returning them and the offset
/// after the single whitespace byte that ends the last one.
fn header_tokens(bytes: &[u8], n: usize) -> Option<(Vec<String>, usize)> {
    let mut tokens = Vec::new();
    let mut i = 0;
    while tokens.len() < n {
        while i < bytes.len() && bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        let start = i;
        while i < bytes.len() && !bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        if start == i {
            return None;
        }
        tokens.push(String::from_utf8_lossy(&bytes[start..i]).into_owned());
    }
    (i < bytes.len()).then_some((tokens, i + 1))
}

fn read_pfm(path: &Path) -> Result<Raw, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::io(path, e))?;
    let fmt = |m: String| ReadError::format(path, m);
    let (t, start) = header_tokens(&bytes, 4).ok_or_else(|| fmt("truncated PFM header".into()))?;
    match t[0].as_str() {
        "Pf" => {}
        "PF" => return Err(fmt("colour PFM (`PF`): X-rays are grayscale (`Pf`)".into())),
        m => return Err(fmt(format!("not a PFM file (magic `{m}`)"))),
    }
    let num = |s: &str, what: &str| -> Result<usize, ReadError> {
        s.parse()
            .map_err(|_| fmt(format!("PFM {what} `{s}` is not a number")))
    };
    let (cols, rows) = (num(&t[1], "width")?, num(&t[2], "height")?);
    let scale: f64 = t[3]
        .parse()
        .map_err(|_| fmt(format!("PFM scale `{}` is not a number", t[3])))?;
    let little = scale < 0.0;
    let need = rows * cols * 4;
    let body = &bytes[start..];
    if body.len() < need {
        return Err(fmt(format!(
            "PFM data truncated: {} bytes for {cols}x{rows} pixels ({need} needed)",
            body.len()
        )));
    }
    let mut data = vec![0f32; rows * cols];
    // The standard's rows run bottom to top.
    for (k, c) in body[..need].chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        let (r, col) = (k / cols, k % cols);
        data[(rows - 1 - r) * cols + col] = v;
    }
    Ok(Raw::plain(rows, cols, data))
}

/// The value of `key` in an NPY header dict (`'key': value`), up to the next top-level comma.
fn npy_field<'h>(header: &'h str, key: &str) -> Option<&'h str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(rest[..end].trim())
}

fn read_npy(path: &Path) -> Result<Raw, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::io(path, e))?;
    let fmt = |m: String| ReadError::format(path, m);
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(fmt("not an NPY file (no \\x93NUMPY magic)".into()));
    }
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(fmt(format!("NPY version {v} is not supported"))),
    };
    let header = bytes
        .get(start..start + len)
        .map(String::from_utf8_lossy)
        .ok_or_else(|| fmt("truncated NPY header".into()))?;
    let field = |k: &str| -> Result<&str, ReadError> {
        npy_field(&header, k)
            .ok_or_else(|| ReadError::field(path, k, "missing from the NPY header"))
    };
    let descr = field("descr")?
        .trim_matches(|c| c == '\'' || c == '"')
        .to_string();
    let fortran = field("fortran_order")? == "True";
    let shape: Vec<usize> = field("shape")?
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| ReadError::field(path, "shape", "not a tuple of sizes"))?;
    let (rows, cols) = match shape[..] {
        [r, c] => (r, c),
        [1, r, c] => (r, c),
        _ => {
            return Err(ReadError::field(
                path,
                "shape",
                format!("{shape:?}: a target is one 2D image (rows, cols) or (1, rows, cols)"),
            ));
        }
    };
    let (order, kind) = descr.split_at(1);
    let little = match order {
        "<" | "|" | "=" => true,
        ">" => false,
        _ => {
            return Err(ReadError::field(
                path,
                "descr",
                format!("`{descr}` is not understood"),
            ));
        }
    };
    let width = match kind {
        "f4" | "i4" | "u4" => 4,
        "f8" | "i8" | "u8" => 8,
        "i2" | "u2" => 2,
        "u1" | "i1" | "b1" => 1,
        _ => {
            return Err(ReadError::field(
                path,
                "descr",
                format!("`{descr}`: supported are float, integer and bool samples"),
            ));
        }
    };
    let body = &bytes[start + len..];
    let need = rows * cols * width;
    if body.len() < need {
        return Err(fmt(format!(
            "NPY data truncated: {} bytes for {rows}x{cols} of `{descr}` ({need} needed)",
            body.len()
        )));
    }
    let word = |c: &[u8]| -> [u8; 8] {
        let mut w = [0u8; 8];
        if little {
            w[..c.len()].copy_from_slice(c);
        } else {
            for (k, b) in c.iter().rev().enumerate() {
                w[k] = *b;
            }
        }
        w
    };
    let values = body[..need].chunks_exact(width).map(|c| {
        let w = word(c);
        match kind {
            "f4" => f32::from_le_bytes([w[0], w[1], w[2], w[3]]),
            "f8" => f64::from_le_bytes(w) as f32,
            "i4" => i32::from_le_bytes([w[0], w[1], w[2], w[3]]) as f32,
            "u4" => u32::from_le_bytes([w[0], w[1], w[2], w[3]]) as f32,
            "i8" => i64::from_le_bytes(w) as f32,
            "u8" => u64::from_le_bytes(w) as f32,
            "i2" => i16::from_le_bytes([w[0], w[1]]) as f32,
            "u2" => u16::from_le_bytes([w[0], w[1]]) as f32,
            "i1" => w[0] as i8 as f32,
            _ => w[0] as f32,
        }
    });
    let data: Vec<f32> = if fortran {
        let col_major: Vec<f32> = values.collect();
        (0..rows * cols)
            .map(|i| col_major[(i % cols) * rows + i / cols])
            .collect()
    } else {
        values.collect()
    };
    Ok(Raw::plain(rows, cols, data))
}

const UNCOMPRESSED: &[&str] = &[
    "1.2.840.10008.1.2",
    "1.2.840.10008.1.2.1",
    "1.2.840.10008.1.2.2",
];

fn read_dicom(path: &Path) -> Result<Raw, ReadError> {
    let mut head = [0u8; 132];
    let has_magic = open(path)?.read_exact(&mut head).is_ok() && &head[128..] == b"DICM";
    if !has_magic {
        return Err(ReadError::format(
            path,
            "not a DICOM file (no DICM preamble); give the image a .png, .tif, .pfm or .npy extension",
        ));
    }
    let obj = dicom_object::OpenFileOptions::new()
        .open_file(path)
        .map_err(|e| ReadError::format(path, format!("cannot parse DICOM file: {e}")))?;
    let label = |t: dicom_core::Tag| format!("({:04X},{:04X})", t.0, t.1);
    let missing = |t, name: &str| {
        ReadError::field(path, format!("{name} {}", label(t)), "missing (required)")
    };
    let text = |t| -> Option<String> {
        obj.get(t)
            .and_then(|e| e.to_str().ok())
            .map(|s| s.trim().to_string())
    };
    let int = |t, name: &str| -> Result<Option<i64>, ReadError> {
        match obj.get(t) {
            None => Ok(None),
            Some(e) => e.to_int::<i64>().map(Some).map_err(|err| {
                ReadError::field(path, format!("{name} {}", label(t)), err.to_string())
            }),
        }
    };
    let need = |t, name: &str| int(t, name)?.ok_or_else(|| missing(t, name));
    let floats = |t| -> Option<Vec<f64>> { obj.get(t).and_then(|e| e.to_multi_float64().ok()) };

    let ts = obj
        .meta()
        .transfer_syntax()
        .trim_end_matches('\0')
        .to_string();
    if !UNCOMPRESSED.contains(&ts.as_str()) {
        return Err(ReadError::field(
            path,
            "TransferSyntaxUID (0002,0010)",
            format!(
                "{ts}: compressed pixel data is not supported; decompress it first (e.g. dcmdjpeg)"
            ),
        ));
    }
    let modality = text(tags::MODALITY).unwrap_or_default();
    if !["DX", "CR", "RTIMAGE", "RG", "XA"].contains(&modality.as_str()) {
        return Err(ReadError::field(
            path,
            "Modality (0008,0060)",
            format!(
                "`{modality}`: a target is a projection radiograph (DX, CR, RTIMAGE, RG or XA)"
            ),
        ));
    }
    let frames = int(tags::NUMBER_OF_FRAMES, "NumberOfFrames")?.unwrap_or(1);
    if frames != 1 {
        return Err(ReadError::field(
            path,
            "NumberOfFrames (0028,0008)",
            format!("{frames}: a target is a single frame"),
        ));
    }
    let samples = int(tags::SAMPLES_PER_PIXEL, "SamplesPerPixel")?.unwrap_or(1);
    if samples != 1 {
        return Err(ReadError::field(
            path,
            "SamplesPerPixel (0028,0002)",
            format!("{samples}: X-rays have one sample per pixel"),
        ));
    }
    let photometric = text(tags::PHOTOMETRIC_INTERPRETATION).ok_or_else(|| {
        missing(
            tags::PHOTOMETRIC_INTERPRETATION,
            "PhotometricInterpretation",
        )
    })?;
    if photometric != "MONOCHROME1" && photometric != "MONOCHROME2" {
        return Err(ReadError::field(
            path,
            "PhotometricInterpretation (0028,0004)",
            format!("`{photometric}`: MONOCHROME1 or MONOCHROME2 expected"),
        ));
    }
    let rows = need(tags::ROWS, "Rows")? as usize;
    let cols = need(tags::COLUMNS, "Columns")? as usize;
    let allocated = need(tags::BITS_ALLOCATED, "BitsAllocated")?;
    let stored = need(tags::BITS_STORED, "BitsStored")?;
    let high = int(tags::HIGH_BIT, "HighBit")?.unwrap_or(stored - 1);
    let signed = int(tags::PIXEL_REPRESENTATION, "PixelRepresentation")?.unwrap_or(0) == 1;
    if ![8, 16, 32].contains(&allocated)
        || stored < 1
        || stored > allocated
        || high + 1 < stored
        || high >= allocated
    {
        return Err(ReadError::field(
            path,
            "BitsAllocated/BitsStored/HighBit",
            format!("{allocated}/{stored}/{high} is not a valid pixel layout"),
        ));
    }
    let element = obj
        .get(tags::PIXEL_DATA)
        .ok_or_else(|| missing(tags::PIXEL_DATA, "PixelData"))?;
    let big_endian = ts == "1.2.840.10008.1.2.2";
    // The file's bytes in file order (the parser decodes OW into native words).
    let bytes: Vec<u8> = match element.value() {
        Value::Primitive(PrimitiveValue::U8(v)) => v.to_vec(),
        Value::Primitive(PrimitiveValue::U16(v)) => v
            .iter()
            .flat_map(|x| {
                if big_endian {
                    x.to_be_bytes()
                } else {
                    x.to_le_bytes()
                }
            })
            .collect(),
        Value::Primitive(PrimitiveValue::I16(v)) => v
            .iter()
            .flat_map(|x| {
                if big_endian {
                    x.to_be_bytes()
                } else {
                    x.to_le_bytes()
                }
            })
            .collect(),
        _ => {
            return Err(ReadError::field(
                path,
                "PixelData (7FE0,0010)",
                "encapsulated or unexpected pixel data is not supported",
            ));
        }
    };
    let width = (allocated / 8) as usize;
    if bytes.len() < rows * cols * width {
        return Err(ReadError::field(
            path,
            "PixelData (7FE0,0010)",
            format!(
                "truncated: {} bytes for {rows}x{cols} pixels of {allocated} bits",
                bytes.len()
            ),
        ));
    }
    let (shift, mask) = ((high + 1 - stored) as u32, (1u64 << stored) - 1);
    let slope = floats(tags::RESCALE_SLOPE)
        .and_then(|v| v.first().copied())
        .unwrap_or(1.0);
    let intercept = floats(tags::RESCALE_INTERCEPT)
        .and_then(|v| v.first().copied())
        .unwrap_or(0.0);
    let data: Vec<f32> = bytes[..rows * cols * width]
        .chunks_exact(width)
        .map(|c| {
            let word = match (width, big_endian) {
                (1, _) => c[0] as u64,
                (2, false) => u16::from_le_bytes([c[0], c[1]]) as u64,
                (2, true) => u16::from_be_bytes([c[0], c[1]]) as u64,
                (_, false) => u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as u64,
                (_, true) => u32::from_be_bytes([c[0], c[1], c[2], c[3]]) as u64,
            };
            let v = (word >> shift) & mask;
            let v = if signed && v & (1 << (stored - 1)) != 0 {
                v as i64 - (1i64 << stored)
            } else {
                v as i64
            };
            (v as f64 * slope + intercept) as f32
        })
        .collect();
    let spacing = floats(tags::IMAGER_PIXEL_SPACING)
        .or_else(|| floats(tags::IMAGE_PLANE_PIXEL_SPACING))
        .or_else(|| floats(tags::PIXEL_SPACING))
        .filter(|v| v.len() == 2 && v.iter().all(|x| x.is_finite() && *x > 0.0))
        .map(|v| [v[0], v[1]]);
    let relationship = text(tags::PIXEL_INTENSITY_RELATIONSHIP).unwrap_or_default();
    let sign = int(
        tags::PIXEL_INTENSITY_RELATIONSHIP_SIGN,
        "PixelIntensityRelationshipSign",
    )?;
    let auto = match (sign, relationship.as_str()) {
        (Some(1), "LIN") => (
            Intensity::LinearTransmission,
            "LinearTransmission (PixelIntensityRelationship LIN, sign +1: values grow with the beam)".to_string(),
        ),
        (Some(1), _) => (
            Intensity::Inverted,
            format!("Inverted (PixelIntensityRelationship {relationship}, sign +1: values grow with the beam)"),
        ),
        (Some(_), _) => (
            Intensity::AsStored,
            format!("as stored (PixelIntensityRelationship {relationship}, sign -1: values grow with attenuation)"),
        ),
        (None, _) if photometric == "MONOCHROME1" => (
            Intensity::Inverted,
            "Inverted (MONOCHROME1: low values are shown white)".to_string(),
        ),
        (None, _) => (Intensity::AsStored, "as stored (MONOCHROME2)".to_string()),
    };
    Ok(Raw {
        rows,
        cols,
        data,
        kind: ImageKind::Other,
        pixel_pitch_mm: spacing,
        auto,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::write_image;
    use dicom_core::{DataElement, VR};
    use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

    fn drr_like(rows: usize, cols: usize) -> Image {
        Image {
            rows,
            cols,
            kind: ImageKind::LineIntegral,
            window: None,
            data: (0..rows * cols)
                .map(|i| ((i / cols) as f32 * 0.37 + (i % cols) as f32 * 0.11).sin() + 1.5)
                .collect(),
        }
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn what_drr_writes_reads_back_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let image = drr_like(7, 5);
        for ext in ["tif", "pfm", "npy"] {
            let path = dir.path().join(format!("t.{ext}"));
            write_image(&path, &image).unwrap();
            let back = read(&path, Intensity::Auto).unwrap();
            assert_eq!((back.image.rows, back.image.cols), (7, 5), "{ext}");
            assert_eq!(
                back.image.data, image.data,
                "{ext}: float formats are exact"
            );
        }
        // PNG: 16 bits over the image's own window, undone on reading.
        let path = dir.path().join("t.png");
        write_image(&path, &image).unwrap();
        let back = read(&path, Intensity::Auto).unwrap();
        let span = image.max() - image.min();
        assert!(max_diff(&back.image.data, &image.data) <= span / 65535.0 * 0.51 + 1e-6);
        assert_eq!(back.image.kind, ImageKind::LineIntegral);
        assert!(back.convention.contains("window"), "{}", back.convention);
        // Inverted negates; rows stay in order.
        let inv = read(&path, Intensity::Inverted).unwrap();
        assert!((inv.image.at(6, 4) + back.image.at(6, 4)).abs() < 1e-6);
    }

    fn png_bytes(
        rows: u32,
        cols: u32,
        color: png::ColorType,
        depth: png::BitDepth,
        px: &[u8],
    ) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, cols, rows);
            enc.set_color(color);
            enc.set_depth(depth);
            enc.write_header().unwrap().write_image_data(px).unwrap();
        }
        out
    }

    #[test]
    fn foreign_png_tiff_and_npy() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("g8.png");
        std::fs::write(
            &p,
            png_bytes(
                2,
                3,
                png::ColorType::Grayscale,
                png::BitDepth::Eight,
                &[0, 10, 20, 30, 40, 255],
            ),
        )
        .unwrap();
        let g = read(&p, Intensity::AsStored).unwrap().image;
        assert_eq!(g.data, vec![0.0, 10.0, 20.0, 30.0, 40.0, 255.0]);
        let p = dir.path().join("g16.png");
        let px: Vec<u8> = [1u16, 300, 65535, 7]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        std::fs::write(
            &p,
            png_bytes(2, 2, png::ColorType::Grayscale, png::BitDepth::Sixteen, &px),
        )
        .unwrap();
        assert_eq!(
            read(&p, Intensity::AsStored).unwrap().image.data,
            vec![1.0, 300.0, 65535.0, 7.0]
        );
        let p = dir.path().join("rgb.png");
        std::fs::write(
            &p,
            png_bytes(
                1,
                2,
                png::ColorType::Rgb,
                png::BitDepth::Eight,
                &[5, 5, 5, 9, 8, 9],
            ),
        )
        .unwrap();
        let e = read(&p, Intensity::AsStored).unwrap_err().to_string();
        assert!(e.contains("colour PNG: pixel (0, 1)"), "{e}");
        // Linear transmission: -ln(v / max), the brightest pixel 0.
        let p = dir.path().join("lin.npy");
        let counts = [1000.0f32, 500.0, 250.0, 0.0];
        std::fs::write(
            &p,
            crate::output::encode_npy(&[2, 2], counts.iter().copied()),
        )
        .unwrap();
        let t = read(&p, Intensity::LinearTransmission).unwrap().image;
        let ln2 = std::f32::consts::LN_2;
        assert!(
            max_diff(&t.data, &[0.0, ln2, 2.0 * ln2, 2.0 * ln2]) < 1e-6,
            "{:?}",
            t.data
        );
        // NPY: big-endian u2, Fortran order, (1, rows, cols).
        let mut npy = b"\x93NUMPY\x01\x00".to_vec();
        let header = "{'descr': '>u2', 'fortran_order': True, 'shape': (1, 2, 3), }";
        let padded = format!("{header:<117}\n");
        npy.extend_from_slice(&(padded.len() as u16).to_le_bytes());
        npy.extend_from_slice(padded.as_bytes());
        for v in [1u16, 4, 2, 5, 3, 6] {
            npy.extend_from_slice(&v.to_be_bytes());
        }
        let p = dir.path().join("f.npy");
        std::fs::write(&p, &npy).unwrap();
        assert_eq!(
            read(&p, Intensity::AsStored).unwrap().image.data,
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        );
        // Errors name the file and what is wrong.
        let p = dir.path().join("three.npy");
        std::fs::write(
            &p,
            crate::output::encode_npy(&[2, 2, 2], (0..8).map(|v| v as f32)),
        )
        .unwrap();
        let e = read(&p, Intensity::AsStored).unwrap_err().to_string();
        assert!(e.contains("field `shape`: [2, 2, 2]"), "{e}");
        let p = dir.path().join("x.jpg");
        std::fs::write(&p, b"x").unwrap();
        assert!(
            read(&p, Intensity::AsStored)
                .unwrap_err()
                .to_string()
                .contains("unsupported image format `.jpg`")
        );
        let p = dir.path().join("short.pfm");
        std::fs::write(&p, b"Pf\n4 4\n-1.0\n\0\0\0\0").unwrap();
        assert!(
            read(&p, Intensity::AsStored)
                .unwrap_err()
                .to_string()
                .contains("PFM data truncated")
        );
        let p = dir.path().join("nan.pfm");
        let mut pfm = b"Pf\n2 1\n-1.0\n".to_vec();
        pfm.extend_from_slice(&1.0f32.to_le_bytes());
        pfm.extend_from_slice(&f32::NAN.to_le_bytes());
        std::fs::write(&p, &pfm).unwrap();
        assert!(
            read(&p, Intensity::AsStored)
                .unwrap_err()
                .to_string()
                .contains("pixel (0, 1) is NaN")
        );
        assert!(matches!(
            read(&dir.path().join("none.png"), Intensity::Auto),
            Err(ReadError::Io { .. })
        ));
    }

    /// A single-frame DX file with 12 stored bits in 16, a rescale, and the given tags.
    fn dx(
        rows: u16,
        cols: u16,
        pixels: &[u16],
        extra: &[(dicom_core::Tag, VR, PrimitiveValue)],
    ) -> InMemDicomObject {
        let mut o = InMemDicomObject::new_empty();
        let mut put = |t, vr, v: PrimitiveValue| o.put(DataElement::new(t, vr, v));
        put(
            tags::SOP_CLASS_UID,
            VR::UI,
            "1.2.840.10008.5.1.4.1.1.1.1".into(),
        );
        put(tags::SOP_INSTANCE_UID, VR::UI, "1.2.3.4".into());
        put(tags::MODALITY, VR::CS, "DX".into());
        put(tags::SAMPLES_PER_PIXEL, VR::US, 1u16.into());
        put(tags::ROWS, VR::US, rows.into());
        put(tags::COLUMNS, VR::US, cols.into());
        put(tags::BITS_ALLOCATED, VR::US, 16u16.into());
        put(tags::BITS_STORED, VR::US, 12u16.into());
        put(tags::HIGH_BIT, VR::US, 11u16.into());
        put(tags::PIXEL_REPRESENTATION, VR::US, 0u16.into());
        put(tags::IMAGER_PIXEL_SPACING, VR::DS, "0.2\\0.25".into());
        put(tags::RESCALE_SLOPE, VR::DS, "2".into());
        put(tags::RESCALE_INTERCEPT, VR::DS, "-10".into());
        for (t, vr, v) in extra {
            put(*t, *vr, v.clone());
        }
        put(
            tags::PIXEL_DATA,
            VR::OW,
            PrimitiveValue::U16(pixels.iter().copied().collect()),
        );
        o
    }

    fn write_dx(o: InMemDicomObject, path: &Path) {
        o.with_meta(
            FileMetaTableBuilder::new()
                .transfer_syntax("1.2.840.10008.1.2.1")
                .media_storage_sop_class_uid("1.2.840.10008.5.1.4.1.1.1.1")
                .media_storage_sop_instance_uid("1.2.3.4"),
        )
        .unwrap()
        .write_to_file(path)
        .unwrap();
    }

    #[test]
    fn dicom_radiographs_and_their_conventions() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ap.dcm");
        // High bits above BitsStored (an overlay) are dropped.
        let pixels = [100u16, 200, 4095, 0xF000 | 7, 50, 60];
        let mono2 = (
            tags::PHOTOMETRIC_INTERPRETATION,
            VR::CS,
            PrimitiveValue::from("MONOCHROME2"),
        );
        write_dx(dx(2, 3, &pixels, std::slice::from_ref(&mono2)), &path);
        let got = read(&path, Intensity::Auto).unwrap();
        let want: Vec<f32> = [100.0, 200.0, 4095.0, 7.0, 50.0, 60.0]
            .iter()
            .map(|v| v * 2.0 - 10.0)
            .collect();
        assert_eq!(got.image.data, want);
        assert_eq!(got.pixel_pitch_mm, Some([0.2, 0.25]));
        assert_eq!(got.convention, "as stored (MONOCHROME2)");
        // MONOCHROME1: negated.
        let mono1 = (
            tags::PHOTOMETRIC_INTERPRETATION,
            VR::CS,
            PrimitiveValue::from("MONOCHROME1"),
        );
        write_dx(dx(2, 3, &pixels, std::slice::from_ref(&mono1)), &path);
        let got = read(&path, Intensity::Auto).unwrap();
        assert_eq!(got.image.data, want.iter().map(|v| -v).collect::<Vec<_>>());
        // The intensity relationship outranks the display: LIN with sign +1 is a detector
        // signal, taken to -ln.
        let lin = (
            tags::PIXEL_INTENSITY_RELATIONSHIP,
            VR::CS,
            PrimitiveValue::from("LIN"),
        );
        let plus = (
            tags::PIXEL_INTENSITY_RELATIONSHIP_SIGN,
            VR::SS,
            PrimitiveValue::from(1i16),
        );
        write_dx(
            dx(2, 3, &pixels, &[mono1.clone(), lin, plus.clone()]),
            &path,
        );
        let got = read(&path, Intensity::Auto).unwrap();
        let max = want.iter().copied().fold(f32::MIN, f32::max);
        assert!(
            (got.image.at(0, 2) - 0.0).abs() < 1e-6
                && (got.image.at(0, 0) - (-(190.0 / max).ln())).abs() < 1e-5
        );
        let log = (
            tags::PIXEL_INTENSITY_RELATIONSHIP,
            VR::CS,
            PrimitiveValue::from("LOG"),
        );
        let minus = (
            tags::PIXEL_INTENSITY_RELATIONSHIP_SIGN,
            VR::SS,
            PrimitiveValue::from(-1i16),
        );
        write_dx(dx(2, 3, &pixels, &[mono1.clone(), log, minus]), &path);
        assert_eq!(read(&path, Intensity::Auto).unwrap().image.data, want);
        // ... and the caller outranks the file.
        assert_eq!(
            read(&path, Intensity::Inverted).unwrap().image.data[0],
            -want[0]
        );

        // Bad files, each naming the field.
        let ct = (tags::MODALITY, VR::CS, PrimitiveValue::from("CT"));
        write_dx(dx(2, 3, &pixels, &[mono2.clone(), ct]), &path);
        let e = read(&path, Intensity::Auto).unwrap_err().to_string();
        assert!(e.contains("field `Modality (0008,0060)`: `CT`"), "{e}");
        let frames = (tags::NUMBER_OF_FRAMES, VR::IS, PrimitiveValue::from("2"));
        write_dx(dx(2, 3, &pixels, &[mono2.clone(), frames]), &path);
        let e = read(&path, Intensity::Auto).unwrap_err().to_string();
        assert!(e.contains("NumberOfFrames (0028,0008)`: 2"), "{e}");
        write_dx(dx(2, 3, &pixels[..4], std::slice::from_ref(&mono2)), &path);
        let e = read(&path, Intensity::Auto).unwrap_err().to_string();
        assert!(e.contains("truncated: 8 bytes"), "{e}");
        write_dx(dx(2, 3, &pixels, &[]), &path);
        let e = read(&path, Intensity::Auto).unwrap_err().to_string();
        assert!(
            e.contains("`PhotometricInterpretation (0028,0004)`: missing (required)"),
            "{e}"
        );
        let p = dir.path().join("noext");
        std::fs::write(&p, b"plain text").unwrap();
        assert!(
            read(&p, Intensity::Auto)
                .unwrap_err()
                .to_string()
                .contains("no DICM preamble")
        );
    }
}
