//! Writing images. Every file is written to a temporary name beside the target and renamed
//! into place, so a failure never leaves a partial output.

use std::io::Write;
use std::path::Path;

use crate::render::{DrrError, Image};
use crate::vocab::ImageKind;

fn io_err(path: &Path, e: impl std::fmt::Display) -> DrrError {
    DrrError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DrrError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| io_err(path, "not a file name"))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_err(path, e));
    }
    Ok(())
}

/// The window a PNG uses: the image's own for display images, else its [min, max].
pub fn png_window(image: &Image) -> (f32, f32) {
    if image.kind == ImageKind::Display16 {
        return (0.0, 65535.0);
    }
    (image.min(), image.max())
}

/// 16-bit grayscale PNG; values are mapped through `png_window`, stated in a text chunk.
pub fn encode_png16(image: &Image) -> Result<(Vec<u8>, (f32, f32)), String> {
    let (lo, hi) = png_window(image);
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
        enc.add_text_chunk("drr:window".into(), format!("{wlo} {whi}"))
            .map_err(|e| e.to_string())?;
        enc.add_text_chunk("drr:kind".into(), format!("{:?}", image.kind))
            .map_err(|e| e.to_string())?;
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(&px).map_err(|e| e.to_string())?;
    }
    Ok((out, (lo, hi)))
}

/// Writes the image to `path`; the format follows the extension.
pub fn write_image(path: &Path, image: &Image) -> Result<String, DrrError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    match ext.as_str() {
        "png" => {
            let (bytes, (lo, hi)) = encode_png16(image).map_err(|e| io_err(path, e))?;
            write_atomic(path, &bytes)?;
            Ok(format!("16-bit PNG, window [{lo}, {hi}] -> [0, 65535]"))
        }
        other => Err(io_err(
            path,
            format!("unsupported output format `.{other}` (supported: .png)"),
        )),
    }
}
