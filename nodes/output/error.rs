//! Why an image was not written: a target the caller can fix (bad input), or an image or disk
//! that failed (a failure).

use std::path::PathBuf;

use super::atomic::WriteError;

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// No extension, or one drr does not write.
    #[error("{}: {} (supported: {})", .path.display(), describe_extension(.extension), supported())]
    Format {
        path: PathBuf,
        /// The extension found (lower case), if any.
        extension: Option<String>,
    },
    #[error("{}: directory {} does not exist", .path.display(), .dir.display())]
    NoDirectory { path: PathBuf, dir: PathBuf },
    #[error("{}: not a file name", .path.display())]
    NotAFileName { path: PathBuf },
    #[error("{}: no images to write", .path.display())]
    NoImages { path: PathBuf },
    /// The views of one file (a `.npy` batch) differ in size.
    #[error(
        "{}: view {index} is {rows}x{cols}, view 0 is {first_rows}x{first_cols}: one .npy needs one shape",
        .path.display()
    )]
    ShapeMismatch {
        path: PathBuf,
        index: usize,
        rows: usize,
        cols: usize,
        first_rows: usize,
        first_cols: usize,
    },
    /// The image's data does not fill its shape.
    #[error("{}: image of {rows}x{cols} pixels holds {values} values; not written", .path.display())]
    Shape {
        path: PathBuf,
        rows: usize,
        cols: usize,
        values: usize,
    },
    #[error("{}: pixel ({row}, {col}) is {value} (not finite); not written", .path.display())]
    NonFinite {
        path: PathBuf,
        row: usize,
        col: usize,
        value: f32,
    },
    /// The encoder refused the image (`format`: `PNG`, `TIFF`, `trace JSON` ...).
    #[error("{}: cannot encode {format}: {source}", .path.display())]
    Encode {
        path: PathBuf,
        format: &'static str,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(transparent)]
    Write(#[from] WriteError),
}

fn describe_extension(extension: &Option<String>) -> String {
    match extension {
        None => "no extension".to_string(),
        Some(e) => format!("unsupported output format `.{e}`"),
    }
}

fn supported() -> String {
    let list: Vec<String> = super::SUPPORTED.iter().map(|e| format!(".{e}")).collect();
    list.join(", ")
}

impl OutputError {
    /// A target or request the caller can fix, rather than an image or a disk that failed.
    pub fn is_bad_input(&self) -> bool {
        match self {
            OutputError::Format { .. }
            | OutputError::NoDirectory { .. }
            | OutputError::NotAFileName { .. }
            | OutputError::NoImages { .. }
            | OutputError::ShapeMismatch { .. } => true,
            OutputError::Shape { .. }
            | OutputError::NonFinite { .. }
            | OutputError::Encode { .. }
            | OutputError::Write(_) => false,
        }
    }

    /// The file this error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            OutputError::Format { path, .. }
            | OutputError::NoDirectory { path, .. }
            | OutputError::NotAFileName { path }
            | OutputError::NoImages { path }
            | OutputError::ShapeMismatch { path, .. }
            | OutputError::Shape { path, .. }
            | OutputError::NonFinite { path, .. }
            | OutputError::Encode { path, .. } => path,
            OutputError::Write(e) => &e.path,
        }
    }
}
