//! Writing images. Every file is written to a temporary name beside the target and renamed
//! into place, so a failure never leaves a partial output: [`write_atomic`] and its kin
//! (`output/atomic.rs`) are the one atomic writer of the crate, for images, volumes and traces.
//!
//! The format follows the extension:
//!
//! | extension | contents |
//! |---|---|
//! | `.png` | 16-bit grayscale, windowed; the window is stated in a `drr:window` text chunk |
//! | `.tif`, `.tiff` | float32 grayscale, one page, uncompressed |
//! | `.pfm` | float32 Portable Float Map (`Pf`), little-endian, rows bottom to top |
//! | `.npy` | NumPy float32 `<f4`, C order, shape `(rows, cols)`; a batch is `(views, rows, cols)` |
//! | `.raw` | float32 little-endian, rows top to bottom, with a MetaImage header `.mhd` beside it |
//!
//! In every format but PFM (whose standard fixes the other order) the first stored row is row 0
//! of [`Image::data`], the detector's top row.

use std::path::{Path, PathBuf};

use crate::render::Image;
use crate::vocab::ImageKind;

mod atomic;
mod error;

pub use atomic::{AtomicFiles, WriteError, write_atomic, write_atomic_all, write_atomic_with};
pub use error::OutputError;

/// Extensions [`write_image`] and [`write_batch`] understand.
pub const SUPPORTED: &[&str] = &["png", "tif", "tiff", "pfm", "npy", "raw"];

/// Options for the float formats.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OutputOptions {
    /// Detector pixel pitch (row, column) in mm; written as the MetaImage `ElementSpacing`.
    pub pixel_pitch_mm: Option<[f64; 2]>,
}

/// The window a PNG uses: the image's own for display images, else its [min, max].
pub fn png_window(image: &Image) -> (f32, f32) {
    if image.kind == ImageKind::Display16 {
        return (0.0, 65535.0);
    }
    (image.min(), image.max())
}

/// 16-bit grayscale PNG; values are mapped through `png_window`, stated in a text chunk.
pub fn encode_png16(image: &Image) -> Result<(Vec<u8>, (f32, f32)), png::EncodingError> {
    encode_png16_window(image, png_window(image))
}

/// 16-bit grayscale PNG with `window` mapped to [0, 65535] (a batch shares one window).
pub fn encode_png16_window(
    image: &Image,
    (lo, hi): (f32, f32),
) -> Result<(Vec<u8>, (f32, f32)), png::EncodingError> {
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut px = Vec::with_capacity(image.data.len() * 2);
    for &v in &image.data {
        let x = ((v - lo) / span).clamp(0.0, 1.0);
        px.extend_from_slice(&((x * 65535.0).round() as u16).to_be_bytes());
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, image.cols as u32, image.rows as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        let (wlo, whi) = match (image.kind, image.window) {
            (ImageKind::Display16, Some(w)) => w,
            _ => (lo, hi),
        };
        enc.add_text_chunk("drr:window".into(), format!("{wlo} {whi}"))?;
        enc.add_text_chunk("drr:kind".into(), format!("{:?}", image.kind))?;
        let mut w = enc.write_header()?;
        w.write_image_data(&px)?;
    }
    Ok((out, (lo, hi)))
}

/// Float32 grayscale TIFF, one page, uncompressed; the image kind goes in ImageDescription.
pub fn encode_tiff(image: &Image) -> Result<Vec<u8>, tiff::TiffError> {
    use tiff::encoder::{TiffEncoder, colortype::Gray32Float};
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let mut enc = TiffEncoder::new(&mut cursor)?;
        let mut page = enc.new_image::<Gray32Float>(image.cols as u32, image.rows as u32)?;
        page.encoder().write_tag(
            tiff::tags::Tag::ImageDescription,
            format!("drr {:?}", image.kind).as_str(),
        )?;
        page.write_data(&image.data)?;
    }
    Ok(cursor.into_inner())
}

/// Portable Float Map, grayscale (`Pf`), little-endian (scale -1.0). The PFM standard stores
/// rows bottom to top, so the file's first row is the image's last. Plastimatch writes PFM
/// top to bottom instead: its files read through this convention appear flipped vertically.
pub fn encode_pfm(image: &Image) -> Vec<u8> {
    let mut out = format!("Pf\n{} {}\n-1.0\n", image.cols, image.rows).into_bytes();
    out.reserve(image.data.len() * 4);
    for row in image.data.chunks_exact(image.cols.max(1)).rev() {
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// NPY format 1.0 of float32 `<f4` in C order with `shape`; the header is padded with spaces
/// so the data starts at a multiple of 64 bytes, as NumPy itself writes.
pub fn encode_npy(shape: &[usize], data: impl Iterator<Item = f32>) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    // A one-element tuple needs its trailing comma.
    let tuple = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {tuple}, }}");
    // magic (6) + version (2) + header length (2) + header + '\n'
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + shape.iter().product::<usize>() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Float32 little-endian pixels, rows top to bottom.
pub fn encode_raw(image: &Image) -> Vec<u8> {
    image.data.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The MetaImage header for a `.raw` file named `data_file` (a bare file name, found beside the
/// header).
pub fn mhd_header(image: &Image, data_file: &str, opts: &OutputOptions) -> String {
    let mut h = String::new();
    h.push_str("ObjectType = Image\nNDims = 2\n");
    h.push_str("BinaryData = True\nBinaryDataByteOrderMSB = False\nCompressedData = False\n");
    h.push_str(&format!("DimSize = {} {}\n", image.cols, image.rows));
    if let Some([row_mm, col_mm]) = opts.pixel_pitch_mm {
        // MetaImage lists x (columns) first.
        h.push_str(&format!("ElementSpacing = {col_mm} {row_mm}\n"));
    }
    h.push_str("ElementType = MET_FLOAT\n");
    // ElementDataFile must come last: readers take the data to follow it.
    h.push_str(&format!("ElementDataFile = {data_file}\n"));
    h
}

fn extension(path: &Path) -> Result<String, OutputError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    if SUPPORTED.contains(&ext.as_str()) {
        return Ok(ext);
    }
    Err(OutputError::Format {
        path: path.to_path_buf(),
        extension: (!ext.is_empty()).then_some(ext),
    })
}

/// Refuses images whose data does not match their shape or holds NaN or infinity.
fn check(path: &Path, image: &Image) -> Result<(), OutputError> {
    if image.rows == 0 || image.cols == 0 || image.data.len() != image.rows * image.cols {
        return Err(OutputError::Shape {
            path: path.to_path_buf(),
            rows: image.rows,
            cols: image.cols,
            values: image.data.len(),
        });
    }
    if let Some(i) = image.data.iter().position(|v| !v.is_finite()) {
        return Err(OutputError::NonFinite {
            path: path.to_path_buf(),
            row: i / image.cols,
            col: i % image.cols,
            value: image.data[i],
        });
    }
    Ok(())
}

/// The `.mhd` beside a `.raw` path.
pub fn mhd_path(raw: &Path) -> PathBuf {
    raw.with_extension("mhd")
}

/// Files to write: (path, contents).
pub type Files = Vec<(PathBuf, Vec<u8>)>;

/// Checks, before anything is rendered, that `path` can take an image: a supported extension
/// and an existing directory. (Whether the disk has room is only known when writing.)
pub fn check_target(path: &Path) -> Result<(), OutputError> {
    extension(path)?;
    check_dir(path)
}

/// Checks that the directory `path` is to be written in exists.
pub fn check_dir(path: &Path) -> Result<(), OutputError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(OutputError::NoDirectory {
            path: path.to_path_buf(),
            dir: dir.to_path_buf(),
        });
    }
    Ok(())
}

/// The files for one image in format `ext`, and the description.
fn encode_one(
    path: &Path,
    ext: &str,
    image: &Image,
    png_window: (f32, f32),
    opts: &OutputOptions,
) -> Result<(Files, String), OutputError> {
    let p = path.to_path_buf();
    let encode = |format: &'static str, source: Box<dyn std::error::Error + Send + Sync>| {
        OutputError::Encode {
            path: path.to_path_buf(),
            format,
            source,
        }
    };
    let float = |what: &str| format!("{what} (values as rendered, {:?}; no window)", image.kind);
    Ok(match ext {
        "png" => {
            let (bytes, (lo, hi)) =
                encode_png16_window(image, png_window).map_err(|e| encode("PNG", e.into()))?;
            (
                vec![(p, bytes)],
                format!("16-bit PNG, window [{lo}, {hi}] -> [0, 65535]"),
            )
        }
        "tif" | "tiff" => {
            let bytes = encode_tiff(image).map_err(|e| encode("TIFF", e.into()))?;
            (vec![(p, bytes)], float("float32 TIFF"))
        }
        "pfm" => (
            vec![(p, encode_pfm(image))],
            float("float32 PFM, rows bottom to top"),
        ),
        "npy" => (
            vec![(
                p,
                encode_npy(&[image.rows, image.cols], image.data.iter().copied()),
            )],
            float(&format!("float32 NPY ({}, {})", image.rows, image.cols)),
        ),
        "raw" => {
            let data_file = path
                .file_name()
                .ok_or_else(|| OutputError::NotAFileName {
                    path: path.to_path_buf(),
                })?
                .to_string_lossy()
                .into_owned();
            let mhd = mhd_path(path);
            let header = mhd_header(image, &data_file, opts);
            let what = float(&format!("float32 raw + MetaImage {}", mhd.display()));
            (
                vec![(p, encode_raw(image)), (mhd, header.into_bytes())],
                what,
            )
        }
        other => {
            return Err(OutputError::Format {
                path: path.to_path_buf(),
                extension: Some(other.to_string()),
            });
        }
    })
}

/// Writes the image to `path`; the format follows the extension.
pub fn write_image(path: &Path, image: &Image) -> Result<String, OutputError> {
    write_image_with(path, image, &OutputOptions::default())
}

/// As [`write_image`], with options for the float formats.
pub fn write_image_with(
    path: &Path,
    image: &Image,
    opts: &OutputOptions,
) -> Result<String, OutputError> {
    let (files, what) = encode_image(path, image, opts)?;
    write_atomic_all(&files)?;
    Ok(what)
}

/// The files [`write_image_with`] writes (one, or a `.raw` and its `.mhd`), and their
/// description, so a caller can write them together with others in one
/// [`write_atomic_all`].
pub fn encode_image(
    path: &Path,
    image: &Image,
    opts: &OutputOptions,
) -> Result<(Files, String), OutputError> {
    let ext = extension(path)?;
    check(path, image)?;
    encode_one(path, &ext, image, png_window(image), opts)
}

/// `dir/stem0003.ext` for view 3 of `dir/stem.ext`.
pub fn batch_path(path: &Path, index: usize) -> PathBuf {
    let stem = path.file_stem().unwrap_or_default().to_string_lossy();
    let name = match path.extension() {
        Some(e) => format!("{stem}{index:04}.{}", e.to_string_lossy()),
        None => format!("{stem}{index:04}"),
    };
    path.with_file_name(name)
}

/// Writes several views: `.npy` as one `(views, rows, cols)` file; the other formats as one
/// file per view, named by [`batch_path`] (`drr.png` -> `drr0000.png`, `drr0001.png`, ...).
/// PNG views share one window (the union of their own) so they compare visually. Every image
/// is checked and encoded, and every file written under a temporary name, before the first
/// is renamed into place: a failure leaves none of the views.
pub fn write_batch(
    path: &Path,
    images: &[Image],
    opts: &OutputOptions,
) -> Result<String, OutputError> {
    let (files, what) = encode_batch(path, images, opts)?;
    write_atomic_all(&files)?;
    Ok(what)
}

/// The files [`write_batch`] writes, and their description.
pub fn encode_batch(
    path: &Path,
    images: &[Image],
    opts: &OutputOptions,
) -> Result<(Files, String), OutputError> {
    let ext = extension(path)?;
    let first = images.first().ok_or_else(|| OutputError::NoImages {
        path: path.to_path_buf(),
    })?;
    for (k, image) in images.iter().enumerate() {
        let at = if ext == "npy" {
            path.to_path_buf()
        } else {
            batch_path(path, k)
        };
        check(&at, image)?;
    }
    if ext == "npy" {
        if let Some(k) = images
            .iter()
            .position(|i| (i.rows, i.cols) != (first.rows, first.cols))
        {
            return Err(OutputError::ShapeMismatch {
                path: path.to_path_buf(),
                index: k,
                rows: images[k].rows,
                cols: images[k].cols,
                first_rows: first.rows,
                first_cols: first.cols,
            });
        }
        let shape = [images.len(), first.rows, first.cols];
        let bytes = encode_npy(&shape, images.iter().flat_map(|i| i.data.iter().copied()));
        let what = format!(
            "float32 NPY ({}, {}, {}) (values as rendered; no window)",
            shape[0], shape[1], shape[2]
        );
        return Ok((vec![(path.to_path_buf(), bytes)], what));
    }
    let window = images
        .iter()
        .map(png_window)
        .reduce(|(a, b), (c, d)| (a.min(c), b.max(d)))
        .unwrap_or((0.0, 1.0));
    let mut what = String::new();
    let mut all = Files::new();
    for (k, image) in images.iter().enumerate() {
        let at = batch_path(path, k);
        let (files, w) = encode_one(&at, &ext, image, window, opts)?;
        all.extend(files);
        if k == 0 {
            what = w;
        }
    }
    let what = format!(
        "{} views {} .. {}: {what}",
        images.len(),
        batch_path(path, 0).display(),
        batch_path(path, images.len() - 1).display()
    );
    Ok((all, what))
}
