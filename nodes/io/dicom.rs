//! DICOM CT reader: a directory holding one image series, or one file (single- or multi-frame),
//! through dicom-rs, to a [`Volume`] in patient LPS millimetres.
//!
//! Geometry (DICOM PS3.3 C.7.6.2.1.1 and 10.7.1.3): ImageOrientationPatient holds the row
//! direction (the way the column index i grows) then the column direction (the way the row index
//! j grows); PixelSpacing is [spacing between rows, spacing between columns], i.e. [along j,
//! along i]. So voxel (i, j, k) lies at
//!
//! ```text
//! IPP_0 + i * PixelSpacing[1] * row_dir + j * PixelSpacing[0] * col_dir + k * step
//! ```
//!
//! where IPP_0 is the ImagePositionPatient of the first slice after sorting along the normal
//! row_dir x col_dir, and `step` is the (checked to be constant) vector between consecutive
//! slice positions. With gantry tilt `step` is not along the normal; the volume's third
//! direction column is `step` normalised, so the grid is sheared, not resampled.
//!
//! Reading is two passes: headers of every file (up to PixelData) to group, sort and check,
//! then the pixels of the chosen series' files.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use dicom_core::Tag;
use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry};
use dicom_core::value::{DicomValueType, PrimitiveValue, Value};
use dicom_dictionary_std::{StandardDataDictionary, tags, uids};
use dicom_object::mem::InMemElement;
use dicom_object::{FileMetaTable, InMemDicomObject, OpenFileOptions};

use super::{Progress, ReadError};
use crate::geometry::{Vec3, cross, dot, norm, scale, sub};
use crate::volume::{Units, Volume, VolumeError};

const IMPLICIT_VR_LE: &str = "1.2.840.10008.1.2";
const EXPLICIT_VR_LE: &str = "1.2.840.10008.1.2.1";
const EXPLICIT_VR_BE: &str = "1.2.840.10008.1.2.2";

/// Relative tolerance on slice steps: a step more than 1% off the median is a gap.
const STEP_TOLERANCE: f64 = 0.01;
/// Absolute tolerance on direction cosines and pixel spacing agreeing between slices.
const GEOMETRY_TOLERANCE: f64 = 1.0e-4;

pub fn read(path: &Path, progress: &dyn Progress) -> Result<Volume, ReadError> {
    let (files, single) = if path.is_dir() {
        (list_dir(path)?, false)
    } else {
        (vec![path.to_path_buf()], true)
    };

    // Pass 1: headers.
    progress.start("reading DICOM headers", files.len() as u64);
    let headers = read_headers(&files, progress);
    progress.finish();
    let (images, not_dicom, not_image) = headers?;
    if single && images.is_empty() {
        let why = if not_dicom > 0 {
            "not a DICOM file (no DICM magic)"
        } else {
            "a DICOM file without an image (no Rows (0028,0010))"
        };
        return Err(ReadError::format(path, why));
    }
    if images.is_empty() {
        let message = if files.is_empty() {
            "empty directory: no DICOM files".to_string()
        } else {
            format!(
                "no DICOM image files among {} files ({not_dicom} not DICOM, {not_image} DICOM without an image)",
                files.len()
            )
        };
        return Err(ReadError::format(path, message));
    }

    let series = single_series(path, images)?;
    let geometry = geometry(path, &series)?;

    // Pass 2: pixels, file by file, each frame to its sorted slot.
    progress.start("reading DICOM slices", geometry.dims[2] as u64);
    let data = read_slices(&series, &geometry, progress);
    progress.finish();
    let data = data?;

    Volume::new(
        geometry.dims,
        geometry.spacing_mm,
        geometry.origin_mm,
        geometry.direction,
        Units::Hounsfield,
        data,
    )
    .map_err(|e| volume_error(path, e))
}

/// The image headers of `files`, and the counts of non-DICOM and non-image files skipped.
fn read_headers(
    files: &[PathBuf],
    progress: &dyn Progress,
) -> Result<(Vec<ImageFile>, usize, usize), ReadError> {
    let mut images = Vec::new();
    let (mut not_dicom, mut not_image) = (0usize, 0usize);
    for (n, file) in files.iter().enumerate() {
        match read_header(file)? {
            Header::NotDicom => not_dicom += 1,
            Header::NotImage => not_image += 1,
            Header::Image(image) => images.push(image),
        }
        progress.advance(n as u64 + 1);
    }
    Ok((images, not_dicom, not_image))
}

/// HU of every voxel: each file's frames rescaled and put at their sorted slice index.
fn read_slices(
    series: &[ImageFile],
    geometry: &Geometry,
    progress: &dyn Progress,
) -> Result<Vec<f32>, ReadError> {
    let [cols, rows, _] = geometry.dims;
    let slice_voxels = rows * cols;
    let mut slots: Vec<Vec<(usize, usize)>> = vec![Vec::new(); series.len()];
    for (k, s) in geometry.order.iter().enumerate() {
        slots[s.file].push((k, s.frame));
    }
    let mut data = vec![0.0f32; geometry.voxel_count];
    let mut done = 0u64;
    for (image, slots) in series.iter().zip(&slots) {
        let pixels = read_pixels(image)?;
        for &(k, frame) in slots {
            let f = &image.frames[frame];
            let stored = &pixels[frame * slice_voxels..(frame + 1) * slice_voxels];
            let out = &mut data[k * slice_voxels..(k + 1) * slice_voxels];
            for (o, &raw) in out.iter_mut().zip(stored) {
                *o = (raw as f64 * f.slope + f.intercept) as f32;
            }
            done += 1;
            progress.advance(done);
        }
    }
    Ok(data)
}

/// Every plain file of the directory (not recursive), in name order so errors are reproducible.
fn list_dir(dir: &Path) -> Result<Vec<PathBuf>, ReadError> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| ReadError::io(dir, e))? {
        let entry = entry.map_err(|e| ReadError::io(dir, e))?;
        let path = entry.path();
        if path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// How the stored pixel values are laid out.
#[derive(Clone, Copy, Debug, PartialEq)]
struct PixelFormat {
    bits_allocated: u32,
    bits_stored: u32,
    high_bit: u32,
    signed: bool,
}

/// Where one frame (a slice) lies and how its values map to HU.
#[derive(Clone, Debug)]
struct Frame {
    position_mm: Vec3,
    /// Row direction then column direction, both unit length.
    orientation: [Vec3; 2],
    /// [between rows, between columns], mm.
    pixel_spacing_mm: [f64; 2],
    slope: f64,
    intercept: f64,
}

#[derive(Debug)]
struct ImageFile {
    path: PathBuf,
    series_uid: String,
    series_description: String,
    modality: String,
    big_endian: bool,
    rows: usize,
    cols: usize,
    format: PixelFormat,
    frames: Vec<Frame>,
    /// SpacingBetweenSlices, else SliceThickness: the step for a lone slice.
    slice_step_mm: Option<f64>,
}

enum Header {
    NotDicom,
    NotImage,
    Image(ImageFile),
}

/// "DICM" at byte 128 (after the preamble) or, for files written without one, at byte 0.
fn is_dicom(path: &Path) -> Result<bool, ReadError> {
    let mut head = Vec::with_capacity(132);
    File::open(path)
        .map_err(|e| ReadError::io(path, e))?
        .take(132)
        .read_to_end(&mut head)
        .map_err(|e| ReadError::io(path, e))?;
    Ok(head.get(128..132) == Some(b"DICM") || head.get(0..4) == Some(b"DICM"))
}

/// Every value length a DICOM file declares must fit in the bytes that follow it. The parser
/// (dicom-rs 0.10) reserves and zero-fills a buffer of the declared length before reading the
/// value, so a few bytes declaring a 4 GiB value would take 4 GiB before failing as truncated
/// (found by the `dicom` fuzz target). This walks the file as the parser reads it, without
/// reading values: the file meta group (explicit VR little endian, as long as its group length
/// says), then the data set in its transfer syntax, step for step with dicom-parser's
/// `DataSetReader` (sequences and items of defined and undefined length, item and sequence
/// delimiters, encapsulated pixel data fragments, an undefined length on any element, VRs from
/// the dictionary in implicit VR, the PixelRepresentation-dependent VR of US-or-SS elements).
/// Every length the parser would size a buffer by must fit in what is left of the file and of
/// every enclosing item or sequence of defined length. Where the parser would fail without
/// allocating (a header cut short, a stray tag), the walk stops and leaves the parser to report
/// it. A deflated data set is not walked (dicom-rs is built without deflate and refuses it).
fn check_declared_lengths(path: &Path) -> Result<(), ReadError> {
    use dicom_core::VR;
    use dicom_core::dictionary::VirtualVr;
    use std::io::{BufReader, Seek, SeekFrom};
    let io = |e| ReadError::io(path, e);
    let file = File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    let mut file = BufReader::new(file);
    let mut cur = 0u64;
    // The bytes at `pos`, if the file holds them all.
    let mut at = |pos: u64, buf: &mut [u8]| -> bool {
        if pos
            .checked_add(buf.len() as u64)
            .is_none_or(|end| end > size)
        {
            return false;
        }
        let moved = match i64::try_from(pos as i128 - cur as i128) {
            Ok(delta) => file.seek_relative(delta).is_ok(),
            Err(_) => file.seek(SeekFrom::Start(pos)).is_ok(),
        };
        let ok = moved && file.read_exact(buf).is_ok();
        // After a failed read the position is unknown: seek from the start next time.
        cur = if ok { pos + buf.len() as u64 } else { u64::MAX };
        ok
    };
    let u16_of = |b: &[u8], big: bool| {
        if big {
            u16::from_be_bytes([b[0], b[1]])
        } else {
            u16::from_le_bytes([b[0], b[1]])
        }
    };
    let u32_of = |b: &[u8], big: bool| {
        if big {
            u32::from_be_bytes([b[0], b[1], b[2], b[3]])
        } else {
            u32::from_le_bytes([b[0], b[1], b[2], b[3]])
        }
    };
    let too_long = |what: String, len: u32, value: u64, limit: u64, within: &str| {
        ReadError::field(
            path,
            what,
            format!(
                "declares {len} bytes at byte {value}, but the {within} has {} more (truncated or corrupt)",
                limit.saturating_sub(value)
            ),
        )
    };
    let mut magic = [0u8; 4];
    let mut pos = if at(128, &mut magic) && &magic == b"DICM" {
        132
    } else {
        4
    };
    let mut signed_pixels: Option<bool> = None;

    // One element header as dicom-rs's decoders read it: tag, VR, length, header bytes.
    let element_header = |at: &mut dyn FnMut(u64, &mut [u8]) -> bool,
                          pos: u64,
                          explicit: bool,
                          big: bool,
                          signed: Option<bool>|
     -> Option<(Tag, VR, u32, u64)> {
        let mut head = [0u8; 8];
        if !at(pos, &mut head) {
            return None;
        }
        let tag = Tag(u16_of(&head[0..], big), u16_of(&head[2..], big));
        let entry = StandardDataDictionary.by_tag(tag);
        let (vr, len, header) = if !explicit {
            // Implicit VR: PixelData and OverlayData are OW, anything else is what the
            // dictionary says (relaxed), or UN.
            let vr = if tag == tags::PIXEL_DATA || (tag.0 >> 8 == 0x60 && tag.1 == 0x3000) {
                VR::OW
            } else {
                entry.map(|e| e.vr().relaxed()).unwrap_or(VR::UN)
            };
            (vr, u32_of(&head[4..], big), 8)
        } else if tag.0 == 0xFFFE {
            // Items and delimiters have no VR.
            (VR::UN, u32_of(&head[4..], big), 8)
        } else {
            let vr = VR::from_binary([head[4], head[5]]).unwrap_or(VR::UN);
            // PS3.5 7.1.2: these VRs have a 16-bit length; every other one, and an unknown
            // one (read as UN), two reserved bytes and a 32-bit length.
            use VR::*;
            if matches!(
                vr,
                AE | AS
                    | AT
                    | CS
                    | DA
                    | DS
                    | DT
                    | FL
                    | FD
                    | IS
                    | LO
                    | LT
                    | PN
                    | SH
                    | SL
                    | SS
                    | ST
                    | TM
                    | UI
                    | UL
                    | US
            ) {
                (vr, u16_of(&head[6..], big) as u32, 8)
            } else {
                let mut long = [0u8; 4];
                if !at(pos + 8, &mut long) {
                    return None;
                }
                (vr, u32_of(&long, big), 12)
            }
        };
        // The parser reads US-or-SS elements as SS once PixelRepresentation says signed.
        let vr = if signed == Some(true) && entry.is_some_and(|e| e.vr() == VirtualVr::Xs) {
            VR::SS
        } else {
            vr
        };
        Some((tag, vr, len, header))
    };

    // The file meta group: explicit VR little endian, (0002,0000) first, then elements until
    // the group length is reached (whatever their group), as dicom-object reads it.
    let Some((tag, _, 4, header)) = element_header(&mut at, pos, true, false, None) else {
        return Ok(());
    };
    let mut group_length = [0u8; 4];
    if tag != Tag(0x0002, 0x0000) || !at(pos + header, &mut group_length) {
        return Ok(());
    }
    let group_length = u32::from_le_bytes(group_length);
    pos += header + 4;
    let (mut explicit, mut big) = (true, false);
    let mut meta_read = 0u32;
    while meta_read < group_length {
        let Some((tag, _, len, header)) = element_header(&mut at, pos, true, false, None) else {
            return Ok(());
        };
        let value = pos + header;
        if len == u32::MAX {
            return Ok(());
        }
        if len as u64 > size.saturating_sub(value) {
            return Err(too_long(tag_label(tag), len, value, size, "file"));
        }
        if tag == tags::TRANSFER_SYNTAX_UID && len <= 64 {
            let mut uid = vec![0u8; len as usize];
            if at(value, &mut uid) {
                match String::from_utf8_lossy(&uid)
                    .trim_end_matches(|c: char| c.is_whitespace() || c == '\0')
                {
                    IMPLICIT_VR_LE => (explicit, big) = (false, false),
                    EXPLICIT_VR_BE => (explicit, big) = (true, true),
                    uids::DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN
                    | uids::JPIP_REFERENCED_DEFLATE
                    | uids::JPIPHTJ2K_REFERENCED_DEFLATE => return Ok(()),
                    _ => (explicit, big) = (true, false),
                }
            }
        }
        pos = value + len as u64;
        meta_read = meta_read.saturating_add(header as u32).saturating_add(len);
    }

    // The data set, as dicom-parser's DataSetReader steps through it.
    struct Open {
        item: bool,
        pixel_data: bool,
        /// Where it ends, for a defined length.
        end: Option<u64>,
    }
    let mut open: Vec<Open> = Vec::new();
    let (mut in_sequence, mut check_ends, mut pixel_sequence_next) = (false, false, false);
    let defined = |len: u32| (len != u32::MAX).then_some(len as u64);
    loop {
        // What is left: the file, or the innermost enclosing sequence or item of defined length.
        let (limit, within) = match open.iter().filter_map(|o| o.end.map(|e| (e, o.item))).min() {
            Some((end, item)) if end < size => (
                end,
                if item {
                    "enclosing item"
                } else {
                    "enclosing sequence"
                },
            ),
            _ => (size, "file"),
        };
        if check_ends {
            // A sequence or item of defined length ends where its length says.
            match open.last() {
                Some(o) if o.end == Some(pos) => {
                    in_sequence = o.item;
                    open.pop();
                    continue;
                }
                Some(o) if o.end.is_some_and(|end| end < pos) => return Ok(()),
                _ => check_ends = false,
            }
        }
        if in_sequence || pixel_sequence_next {
            // An item header (or a delimiter).
            if pixel_sequence_next {
                open.push(Open {
                    item: false,
                    pixel_data: true,
                    end: None,
                });
            }
            let mut head = [0u8; 8];
            if !at(pos, &mut head) {
                return Ok(());
            }
            let (tag, len) = (
                Tag(u16_of(&head[0..], big), u16_of(&head[2..], big)),
                u32_of(&head[4..], big),
            );
            pos += 8;
            let first_fragment = std::mem::take(&mut pixel_sequence_next);
            match (tag.1, tag.0 == 0xFFFE) {
                (0xE000, true) => {
                    let Some(pixel_data) = open.last().map(|o| o.pixel_data) else {
                        return Ok(());
                    };
                    if defined(len).is_some_and(|len| len > limit.saturating_sub(pos)) {
                        return Err(too_long("an item".into(), len, pos, limit, within));
                    }
                    in_sequence = false;
                    open.push(Open {
                        item: true,
                        pixel_data,
                        end: defined(len).map(|len| pos + len),
                    });
                    check_ends |= len == 0;
                }
                (0xE00D, true) if !first_fragment && len == 0 => {
                    open.pop();
                    in_sequence = true;
                    check_ends = true;
                }
                (0xE0DD, true) => {
                    open.pop();
                    in_sequence = false;
                    check_ends |= !first_fragment;
                }
                _ => return Ok(()),
            }
            continue;
        }
        if let Some(Open {
            item: true,
            pixel_data: true,
            end,
        }) = open.last()
        {
            // A pixel data fragment (or the offset table): bytes, read whole.
            let Some(end) = *end else { return Ok(()) };
            pos = end;
            check_ends = true;
            continue;
        }
        let Some((tag, vr, len, header)) =
            element_header(&mut at, pos, explicit, big, signed_pixels)
        else {
            return Ok(());
        };
        let value = pos + header;
        pos = value;
        if vr == VR::SQ
            || (len == u32::MAX && tag != tags::PIXEL_DATA && tag != Tag(0xFFFE, 0xE00D))
        {
            if defined(len).is_some_and(|len| len > limit.saturating_sub(value)) {
                return Err(too_long(tag_label(tag), len, value, limit, within));
            }
            in_sequence = true;
            open.push(Open {
                item: false,
                pixel_data: false,
                end: defined(len).map(|len| value + len),
            });
            check_ends |= len == 0;
            continue;
        }
        if tag == Tag(0xFFFE, 0xE00D) {
            // An item delimiter outside any sequence is skipped.
            if open.pop().is_some() {
                in_sequence = true;
                check_ends = true;
            }
            continue;
        }
        if len == u32::MAX {
            // Encapsulated pixel data: items of fragments follow.
            pixel_sequence_next = true;
            continue;
        }
        // A value, read whole: the parser reads len / width numbers and goes on from the end
        // of the value as if it had read them all; a length that is not a multiple of the
        // width (invalid, PS3.5 6.2) would put it out of step with the file.
        let width = match vr {
            VR::SS | VR::US | VR::OW => 2,
            VR::AT | VR::FL | VR::OF | VR::SL | VR::UL | VR::OL => 4,
            VR::FD | VR::OD | VR::SV | VR::UV | VR::OV => 8,
            _ => 1,
        };
        let width = if StandardDataDictionary
            .by_tag(tag)
            .is_some_and(|e| e.vr() == VirtualVr::Xs)
        {
            2
        } else {
            width
        };
        let what = || {
            if tag.0 == 0xFFFE {
                "an item".to_string()
            } else {
                tag_label(tag)
            }
        };
        if len % width != 0 {
            return Err(ReadError::field(
                path,
                what(),
                format!(
                    "a value length of {len} bytes is not a multiple of {width} ({vr}, at byte {value})"
                ),
            ));
        }
        if len as u64 > limit.saturating_sub(value) {
            return Err(too_long(what(), len, value, limit, within));
        }
        if tag == tags::PIXEL_REPRESENTATION && matches!(vr, VR::US | VR::OW) && len >= 2 {
            let mut first = [0u8; 2];
            if at(value, &mut first) {
                signed_pixels = Some(u16_of(&first, big) != 0);
            }
        }
        pos = value + len as u64;
        check_ends = true;
    }
}

fn read_header(path: &Path) -> Result<Header, ReadError> {
    if !is_dicom(path)? {
        return Ok(Header::NotDicom);
    }
    check_declared_lengths(path)?;
    let obj = OpenFileOptions::new()
        .read_until(tags::PIXEL_DATA)
        .open_file(path)
        .map_err(|e| {
            let ts = transfer_syntax_of(path)
                .map(|ts| format!(" (transfer syntax {})", ts_label(&ts)))
                .unwrap_or_default();
            ReadError::format(path, format!("cannot parse DICOM file{ts}: {e}"))
        })?;
    if obj.get(tags::ROWS).is_none() {
        return Ok(Header::NotImage);
    }

    let ts = obj.meta().transfer_syntax();
    let big_endian = match ts {
        IMPLICIT_VR_LE | EXPLICIT_VR_LE => false,
        EXPLICIT_VR_BE => true,
        _ => {
            return Err(ReadError::field(
                path,
                "TransferSyntaxUID (0002,0010)",
                format!(
                    "{}: compressed or encapsulated pixel data is not supported (only uncompressed implicit/explicit VR little endian and explicit VR big endian)",
                    ts_label(ts)
                ),
            ));
        }
    };
    let f = Fields { path, obj: &obj };

    let modality = f.opt_str(tags::MODALITY)?.unwrap_or_default();
    if !modality.is_empty() && modality != "CT" {
        return Err(f.err(
            tags::MODALITY,
            format!("{modality:?}: only CT is supported"),
        ));
    }
    let samples = f.opt_uint(tags::SAMPLES_PER_PIXEL)?.unwrap_or(1);
    if samples != 1 {
        return Err(f.err(
            tags::SAMPLES_PER_PIXEL,
            format!("{samples}: only single-sample (grey) images are supported"),
        ));
    }
    let photometric = f
        .opt_str(tags::PHOTOMETRIC_INTERPRETATION)?
        .unwrap_or_else(|| "MONOCHROME2".into());
    if photometric != "MONOCHROME2" && photometric != "MONOCHROME1" {
        return Err(f.err(
            tags::PHOTOMETRIC_INTERPRETATION,
            format!("{photometric:?}: only MONOCHROME1/MONOCHROME2 are supported"),
        ));
    }
    for tag in [tags::FLOAT_PIXEL_DATA, tags::DOUBLE_FLOAT_PIXEL_DATA] {
        if obj.get(tag).is_some() {
            return Err(f.err(tag, "floating-point pixel data is not supported"));
        }
    }

    let rows = f.uint(tags::ROWS)?;
    let cols = f.uint(tags::COLUMNS)?;
    if rows == 0 || cols == 0 {
        return Err(f.err(
            if rows == 0 { tags::ROWS } else { tags::COLUMNS },
            format!("{rows} rows x {cols} columns: an empty image"),
        ));
    }
    let bits_allocated = f.uint(tags::BITS_ALLOCATED)?;
    if ![8, 16, 32].contains(&bits_allocated) {
        return Err(f.err(
            tags::BITS_ALLOCATED,
            format!("{bits_allocated} (only 8, 16 and 32 are supported)"),
        ));
    }
    let bits_stored = f.opt_uint(tags::BITS_STORED)?.unwrap_or(bits_allocated);
    if bits_stored == 0 || bits_stored > bits_allocated {
        return Err(f.err(
            tags::BITS_STORED,
            format!("{bits_stored} with BitsAllocated {bits_allocated}"),
        ));
    }
    let high_bit = f.opt_uint(tags::HIGH_BIT)?.unwrap_or(bits_stored - 1);
    if high_bit >= bits_allocated || high_bit + 1 < bits_stored {
        return Err(f.err(
            tags::HIGH_BIT,
            format!("{high_bit} with BitsStored {bits_stored}, BitsAllocated {bits_allocated}"),
        ));
    }
    let signed = match f.uint(tags::PIXEL_REPRESENTATION)? {
        0 => false,
        1 => true,
        v => {
            return Err(f.err(
                tags::PIXEL_REPRESENTATION,
                format!("{v} (0 unsigned or 1 signed)"),
            ));
        }
    };
    let format = PixelFormat {
        bits_allocated,
        bits_stored,
        high_bit,
        signed,
    };

    let frame_count = match f.opt_str(tags::NUMBER_OF_FRAMES)? {
        None => 1,
        Some(s) => match s.parse::<usize>() {
            Ok(n) if n > 0 => n,
            _ => return Err(f.err(tags::NUMBER_OF_FRAMES, format!("{s:?} is not a count"))),
        },
    };
    // The frames must fit in the file: checked before anything is sized by the frame count
    // (a lone frame's size is checked against its PixelData).
    let file_bytes = std::fs::metadata(path)
        .map_err(|e| ReadError::io(path, e))?
        .len();
    let image_bytes = (rows as u64) * (cols as u64) * u64::from(bits_allocated / 8);
    if frame_count > 1
        && image_bytes
            .checked_mul(frame_count as u64)
            .is_none_or(|n| n > file_bytes)
    {
        return Err(f.err(
            tags::NUMBER_OF_FRAMES,
            format!(
                "{frame_count} frames of {rows} x {cols} x {} bytes do not fit in the file's {file_bytes} bytes",
                bits_allocated / 8
            ),
        ));
    }
    let slice_step_mm = [tags::SPACING_BETWEEN_SLICES, tags::SLICE_THICKNESS]
        .into_iter()
        .find_map(|tag| {
            f.find(tag, tags::PIXEL_MEASURES_SEQUENCE, 0)
                .and_then(|e| e.to_float64().ok())
                .filter(|v| v.is_finite() && *v > 0.0)
        });
    let per_frame_positions = obj
        .get(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)
        .and_then(|e| e.items())
        .is_some_and(|items| {
            items.len() == frame_count
                && items
                    .iter()
                    .all(|i| i.get(tags::PLANE_POSITION_SEQUENCE).is_some())
        });

    let mut frames = Vec::with_capacity(frame_count);
    for frame in 0..frame_count {
        let orientation = f.floats(
            tags::IMAGE_ORIENTATION_PATIENT,
            tags::PLANE_ORIENTATION_SEQUENCE,
            frame,
            6,
        )?;
        let row_dir = [orientation[0], orientation[1], orientation[2]];
        let col_dir = [orientation[3], orientation[4], orientation[5]];
        let (nr, nc) = (norm(row_dir), norm(col_dir));
        if !(nr > 0.5 && nc > 0.5 && nr < 1.5 && nc < 1.5)
            || dot(row_dir, col_dir).abs() > 0.01 * nr * nc
        {
            return Err(f.err(
                tags::IMAGE_ORIENTATION_PATIENT,
                format!(
                    "{orientation:?}: the row and column directions must be orthogonal unit vectors"
                ),
            ));
        }
        let orientation = [scale(row_dir, 1.0 / nr), scale(col_dir, 1.0 / nc)];

        let spacing = f.floats(tags::PIXEL_SPACING, tags::PIXEL_MEASURES_SEQUENCE, frame, 2)?;
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(f.err(
                tags::PIXEL_SPACING,
                format!("{spacing:?}: spacing must be positive"),
            ));
        }

        let position_mm = if per_frame_positions || frame_count == 1 {
            let p = f.floats(
                tags::IMAGE_POSITION_PATIENT,
                tags::PLANE_POSITION_SEQUENCE,
                frame,
                3,
            )?;
            [p[0], p[1], p[2]]
        } else {
            // A legacy multi-frame file: frames stacked along the normal from one position.
            let p = f.floats(
                tags::IMAGE_POSITION_PATIENT,
                tags::PLANE_POSITION_SEQUENCE,
                0,
                3,
            )?;
            let step = slice_step_mm.ok_or_else(|| {
                f.err(
                    tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
                    format!(
                        "missing: {frame_count} frames without per-frame positions or SpacingBetweenSlices (0018,0088)"
                    ),
                )
            })?;
            let normal = cross(orientation[0], orientation[1]);
            crate::geometry::add([p[0], p[1], p[2]], scale(normal, step * frame as f64))
        };

        let slope = f.opt_float(tags::RESCALE_SLOPE, frame)?.unwrap_or(1.0);
        let intercept = f.opt_float(tags::RESCALE_INTERCEPT, frame)?.unwrap_or(0.0);
        if slope == 0.0 {
            return Err(f.err(tags::RESCALE_SLOPE, "0 would erase the image"));
        }
        frames.push(Frame {
            position_mm,
            orientation,
            pixel_spacing_mm: [spacing[0], spacing[1]],
            slope,
            intercept,
        });
    }

    Ok(Header::Image(ImageFile {
        path: path.to_path_buf(),
        series_uid: f.string(tags::SERIES_INSTANCE_UID)?,
        series_description: f.opt_str(tags::SERIES_DESCRIPTION)?.unwrap_or_default(),
        modality,
        big_endian,
        rows: rows as usize,
        cols: cols as usize,
        format,
        frames,
        slice_step_mm,
    }))
}

/// The image files of the one series present; several series are an error listing them.
fn single_series(dir: &Path, images: Vec<ImageFile>) -> Result<Vec<ImageFile>, ReadError> {
    let mut by_uid: BTreeMap<String, Vec<ImageFile>> = BTreeMap::new();
    for image in images {
        by_uid
            .entry(image.series_uid.clone())
            .or_default()
            .push(image);
    }
    if by_uid.len() == 1 {
        if let Some((_, files)) = by_uid.pop_first() {
            return Ok(files);
        }
    }
    let list: Vec<String> = by_uid
        .iter()
        .map(|(uid, files)| {
            let first = &files[0];
            let slices: usize = files.iter().map(|f| f.frames.len()).sum();
            format!(
                "{uid} ({:?}, {}, {slices} slices)",
                first.series_description, first.modality
            )
        })
        .collect();
    Err(ReadError::field(
        dir,
        "SeriesInstanceUID (0020,000E)",
        format!(
            "{} image series in one directory; put one series per directory: {}",
            list.len(),
            list.join("; ")
        ),
    ))
}

#[derive(Clone, Copy, Debug)]
struct SliceRef {
    file: usize,
    frame: usize,
}

struct Geometry {
    dims: [usize; 3],
    voxel_count: usize,
    spacing_mm: [f64; 3],
    origin_mm: Vec3,
    direction: [[f64; 3]; 3],
    /// order[k]: the file and frame of slice k.
    order: Vec<SliceRef>,
}

fn geometry(dir: &Path, series: &[ImageFile]) -> Result<Geometry, ReadError> {
    let first = &series[0];
    let reference = &first.frames[0];
    let mut slices = Vec::new();
    for (file, image) in series.iter().enumerate() {
        if image.rows != first.rows || image.cols != first.cols {
            return Err(ReadError::field(
                &image.path,
                "Rows/Columns (0028,0010)/(0028,0011)",
                format!(
                    "{} x {} differs from {} x {} in {}",
                    image.rows,
                    image.cols,
                    first.rows,
                    first.cols,
                    first.path.display()
                ),
            ));
        }
        for (frame, f) in image.frames.iter().enumerate() {
            let off = |a: &[f64], b: &[f64]| {
                a.iter()
                    .zip(b)
                    .any(|(x, y)| (x - y).abs() > GEOMETRY_TOLERANCE)
            };
            if off(&f.orientation.concat(), &reference.orientation.concat()) {
                return Err(ReadError::field(
                    &image.path,
                    "ImageOrientationPatient (0020,0037)",
                    format!(
                        "{:?} differs from {:?} in {}",
                        f.orientation.concat(),
                        reference.orientation.concat(),
                        first.path.display()
                    ),
                ));
            }
            if off(&f.pixel_spacing_mm, &reference.pixel_spacing_mm) {
                return Err(ReadError::field(
                    &image.path,
                    "PixelSpacing (0028,0030)",
                    format!(
                        "{:?} differs from {:?} in {}",
                        f.pixel_spacing_mm,
                        reference.pixel_spacing_mm,
                        first.path.display()
                    ),
                ));
            }
            slices.push(SliceRef { file, frame });
        }
    }

    let [row_dir, col_dir] = reference.orientation;
    let normal = cross(row_dir, col_dir);
    let frame_of = |s: &SliceRef| &series[s.file].frames[s.frame];
    let position = |s: &SliceRef| frame_of(s).position_mm;
    let depth = |s: &SliceRef| dot(position(s), normal);
    let describe = |s: &SliceRef| {
        let image = &series[s.file];
        let frame = if image.frames.len() > 1 {
            format!(" frame {}", s.frame + 1)
        } else {
            String::new()
        };
        format!("{}{frame} at {:?} mm", image.path.display(), position(s))
    };
    slices.sort_by(|a, b| depth(a).total_cmp(&depth(b)));

    let n = slices.len();
    let step_mm: Vec3 = if n == 1 {
        scale(normal, first.slice_step_mm.unwrap_or(1.0))
    } else {
        let steps: Vec<f64> = slices
            .windows(2)
            .map(|w| depth(&w[1]) - depth(&w[0]))
            .collect();
        let mut sorted = steps.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        for (s, &d) in steps.iter().enumerate() {
            let (a, b) = (&slices[s], &slices[s + 1]);
            if d < 1.0e-6 || d < STEP_TOLERANCE * median {
                return Err(ReadError::field(
                    &series[b.file].path,
                    "ImagePositionPatient (0020,0032)",
                    format!(
                        "duplicate slice position: {} and {} are {d:.4} mm apart along the normal",
                        describe(a),
                        describe(b)
                    ),
                ));
            }
            if (d - median).abs() > STEP_TOLERANCE * median {
                let what = if d > median {
                    let missing = (d / median).round() - 1.0;
                    format!("a gap (about {missing} missing slice(s))")
                } else {
                    "uneven spacing".to_string()
                };
                return Err(ReadError::field(
                    &series[b.file].path,
                    "ImagePositionPatient (0020,0032)",
                    format!(
                        "{what}: step of {d:.4} mm between {} and {}, median step {median:.4} mm",
                        describe(a),
                        describe(b)
                    ),
                ));
            }
        }
        // The mean step; every actual step must match it in 3D, not only along the normal,
        // or the slices do not form a (possibly sheared) regular grid.
        let mean = scale(
            sub(position(&slices[n - 1]), position(&slices[0])),
            1.0 / (n - 1) as f64,
        );
        for w in slices.windows(2) {
            let step = sub(position(&w[1]), position(&w[0]));
            if norm(sub(step, mean)) > STEP_TOLERANCE * norm(mean) {
                return Err(ReadError::field(
                    &series[w[1].file].path,
                    "ImagePositionPatient (0020,0032)",
                    format!(
                        "slice positions do not lie on a line: step {step:?} mm from {} differs from the mean step {mean:?} mm",
                        describe(&w[0])
                    ),
                ));
            }
        }
        mean
    };
    let step_len_mm = norm(step_mm);
    let step_dir = scale(step_mm, 1.0 / step_len_mm);

    let dims = [first.cols, first.rows, n];
    let voxel_count = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| {
            ReadError::field(dir, "Rows/Columns/slices", format!("{dims:?} overflows"))
        })?;
    let mut direction = [[0.0; 3]; 3];
    for r in 0..3 {
        direction[r] = [row_dir[r], col_dir[r], step_dir[r]];
    }
    let ps = reference.pixel_spacing_mm;
    Ok(Geometry {
        dims,
        voxel_count,
        spacing_mm: [ps[1], ps[0], step_len_mm],
        origin_mm: position(&slices[0]),
        direction,
        order: slices,
    })
}

/// The stored values of every frame of `image`, decoded to integers (before rescaling).
fn read_pixels(image: &ImageFile) -> Result<Vec<i64>, ReadError> {
    let path = image.path.as_path();
    let obj = OpenFileOptions::new()
        .open_file(path)
        .map_err(|e| ReadError::format(path, format!("cannot parse DICOM file: {e}")))?;
    let label = tag_label(tags::PIXEL_DATA);
    let element = obj
        .get(tags::PIXEL_DATA)
        .ok_or_else(|| ReadError::field(path, label.clone(), "missing (required)"))?;
    let be = image.big_endian;
    // Rebuild the bytes in file order: the parser decodes OW into native u16 words.
    let bytes: Vec<u8> = match element.value() {
        Value::Primitive(PrimitiveValue::U8(v)) => v.to_vec(),
        Value::Primitive(PrimitiveValue::U16(v)) => words(
            v.iter()
                .map(|x| if be { x.to_be_bytes() } else { x.to_le_bytes() }),
        ),
        Value::Primitive(PrimitiveValue::I16(v)) => words(
            v.iter()
                .map(|x| if be { x.to_be_bytes() } else { x.to_le_bytes() }),
        ),
        Value::Primitive(PrimitiveValue::U32(v)) => words(
            v.iter()
                .map(|x| if be { x.to_be_bytes() } else { x.to_le_bytes() }),
        ),
        Value::Primitive(PrimitiveValue::I32(v)) => words(
            v.iter()
                .map(|x| if be { x.to_be_bytes() } else { x.to_le_bytes() }),
        ),
        Value::PixelSequence(_) => {
            return Err(ReadError::field(
                path,
                label,
                "encapsulated (compressed) pixel data is not supported",
            ));
        }
        other => {
            return Err(ReadError::field(
                path,
                label,
                format!("unexpected value type {:?}", other.value_type()),
            ));
        }
    };

    let format = image.format;
    let sample_bytes = (format.bits_allocated / 8) as usize;
    let expected = image
        .rows
        .checked_mul(image.cols)
        .and_then(|v| v.checked_mul(image.frames.len()))
        .and_then(|v| v.checked_mul(sample_bytes))
        .ok_or_else(|| {
            ReadError::field(path, "Rows/Columns/NumberOfFrames", "image size overflows")
        })?;
    if bytes.len() < expected {
        return Err(ReadError::field(
            path,
            label,
            format!(
                "truncated: {} bytes, expected {expected} (Rows {} x Columns {} x {} frame(s) x {sample_bytes} bytes)",
                bytes.len(),
                image.rows,
                image.cols,
                image.frames.len()
            ),
        ));
    }

    let shift = format.high_bit + 1 - format.bits_stored;
    let mask = (1u64 << format.bits_stored) - 1;
    let sign_bit = 1u64 << (format.bits_stored - 1);
    let values = bytes[..expected]
        .chunks_exact(sample_bytes)
        .map(|c| {
            let container = match (c.len(), be) {
                (1, _) => c[0] as u64,
                (2, false) => u16::from_le_bytes([c[0], c[1]]) as u64,
                (2, true) => u16::from_be_bytes([c[0], c[1]]) as u64,
                (_, false) => u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as u64,
                (_, true) => u32::from_be_bytes([c[0], c[1], c[2], c[3]]) as u64,
            };
            // Bits outside BitsStored (overlays, padding) are dropped; signed values are
            // sign-extended from bit BitsStored - 1.
            let v = (container >> shift) & mask;
            if format.signed && v & sign_bit != 0 {
                v as i64 - (1i64 << format.bits_stored)
            } else {
                v as i64
            }
        })
        .collect();
    Ok(values)
}

fn words<const N: usize>(it: impl Iterator<Item = [u8; N]>) -> Vec<u8> {
    it.flatten().collect()
}

/// Field access naming the file and tag in every error. Values of the enhanced multi-frame
/// functional groups are looked up per frame, then shared, then at the top level.
struct Fields<'a> {
    path: &'a Path,
    obj: &'a InMemDicomObject,
}

impl<'a> Fields<'a> {
    fn err(&self, tag: Tag, message: impl Into<String>) -> ReadError {
        ReadError::field(self.path, tag_label(tag), message)
    }

    fn missing(&self, tag: Tag) -> ReadError {
        self.err(tag, "missing (required)")
    }

    fn find(&self, tag: Tag, group: Tag, frame: usize) -> Option<&'a InMemElement> {
        let in_group = |seq: Tag, item: usize| {
            self.obj
                .get(seq)?
                .items()?
                .get(item)?
                .get(group)?
                .items()?
                .first()?
                .get(tag)
        };
        in_group(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE, frame)
            .or_else(|| in_group(tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE, 0))
            .or_else(|| self.obj.get(tag))
    }

    fn opt_str(&self, tag: Tag) -> Result<Option<String>, ReadError> {
        match self.obj.get(tag) {
            None => Ok(None),
            Some(e) => {
                let s = e
                    .to_str()
                    .map_err(|err| self.err(tag, format!("not text: {err}")))?;
                let s = s.trim_matches(|c: char| c.is_whitespace() || c == '\0');
                Ok((!s.is_empty()).then(|| s.to_string()))
            }
        }
    }

    fn string(&self, tag: Tag) -> Result<String, ReadError> {
        self.opt_str(tag)?.ok_or_else(|| self.missing(tag))
    }

    fn opt_uint(&self, tag: Tag) -> Result<Option<u32>, ReadError> {
        match self.obj.get(tag) {
            None => Ok(None),
            Some(e) if e.value().multiplicity() == 0 => Ok(None),
            Some(e) => e.to_int::<u32>().map(Some).map_err(|err| {
                self.err(
                    tag,
                    format!(
                        "{:?} is not an unsigned integer: {err}",
                        e.to_str().unwrap_or_default()
                    ),
                )
            }),
        }
    }

    fn uint(&self, tag: Tag) -> Result<u32, ReadError> {
        self.opt_uint(tag)?.ok_or_else(|| self.missing(tag))
    }

    fn opt_float(&self, tag: Tag, frame: usize) -> Result<Option<f64>, ReadError> {
        let Some(e) = self.find(tag, tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE, frame) else {
            return Ok(None);
        };
        if e.value().multiplicity() == 0 {
            return Ok(None);
        }
        match e.to_float64() {
            Ok(v) if v.is_finite() => Ok(Some(v)),
            _ => Err(self.err(
                tag,
                format!(
                    "{:?} is not a finite number",
                    e.to_str().unwrap_or_default()
                ),
            )),
        }
    }

    /// Exactly `count` finite numbers.
    fn floats(
        &self,
        tag: Tag,
        group: Tag,
        frame: usize,
        count: usize,
    ) -> Result<Vec<f64>, ReadError> {
        let e = self
            .find(tag, group, frame)
            .ok_or_else(|| self.missing(tag))?;
        let text = || e.to_str().map(|s| s.into_owned()).unwrap_or_default();
        let values = e
            .to_multi_float64()
            .map_err(|_| self.err(tag, format!("{:?} is not numeric", text())))?;
        if values.len() != count || values.iter().any(|v| !v.is_finite()) {
            return Err(self.err(
                tag,
                format!("{:?}: expected {count} finite numbers", text()),
            ));
        }
        Ok(values)
    }
}

/// "ImagePositionPatient (0020,0032)".
fn tag_label(tag: Tag) -> String {
    match StandardDataDictionary.by_tag(tag) {
        Some(entry) => format!("{} {tag}", entry.alias()),
        None => tag.to_string(),
    }
}

fn transfer_syntax_of(path: &Path) -> Option<String> {
    let mut file = File::open(path).ok()?;
    let mut preamble = [0u8; 128];
    file.read_exact(&mut preamble).ok()?;
    let meta = FileMetaTable::from_reader(file).ok()?;
    Some(meta.transfer_syntax().to_string())
}

/// The UID with its name where it is a common one.
fn ts_label(uid: &str) -> String {
    let name = match uid {
        IMPLICIT_VR_LE => "Implicit VR Little Endian",
        EXPLICIT_VR_LE => "Explicit VR Little Endian",
        EXPLICIT_VR_BE => "Explicit VR Big Endian",
        "1.2.840.10008.1.2.1.98" => "Encapsulated Uncompressed Explicit VR Little Endian",
        "1.2.840.10008.1.2.1.99" => "Deflated Explicit VR Little Endian",
        "1.2.840.10008.1.2.5" => "RLE Lossless",
        "1.2.840.10008.1.2.4.50" => "JPEG Baseline",
        "1.2.840.10008.1.2.4.51" => "JPEG Extended",
        "1.2.840.10008.1.2.4.57" => "JPEG Lossless",
        "1.2.840.10008.1.2.4.70" => "JPEG Lossless SV1",
        "1.2.840.10008.1.2.4.80" => "JPEG-LS Lossless",
        "1.2.840.10008.1.2.4.81" => "JPEG-LS Near-Lossless",
        "1.2.840.10008.1.2.4.90" => "JPEG 2000 Lossless",
        "1.2.840.10008.1.2.4.91" => "JPEG 2000",
        "1.2.840.10008.1.2.4.201" => "HTJ2K Lossless",
        "1.2.840.10008.1.2.4.202" => "HTJ2K Lossless RPCL",
        "1.2.840.10008.1.2.4.203" => "HTJ2K",
        _ => return uid.to_string(),
    };
    format!("{uid} ({name})")
}

fn volume_error(path: &Path, e: VolumeError) -> ReadError {
    match e {
        VolumeError::Field { field, message } => ReadError::field(path, field, message),
    }
}
