//! Volume readers: NIfTI, DICOM series, MetaImage and NRRD, each to a [`Volume`] in world
//! (LPS, mm) coordinates with its direction cosines honoured; and writers for MetaImage and
//! NRRD, used by tests and to hand volumes to other tools.

pub mod dicom;
pub mod metaimage;
pub mod nifti;
pub mod nrrd;
mod raw;

use std::path::{Path, PathBuf};

use crate::volume::Volume;

/// Why a volume could not be read: always names the file and, where it applies, the header
/// field and the value found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReadError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: field `{field}`: {message}")]
    Field { path: PathBuf, field: String, message: String },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
}

impl ReadError {
    pub fn io(path: &Path, e: impl std::fmt::Display) -> ReadError {
        ReadError::Io { path: path.to_path_buf(), message: e.to_string() }
    }
    pub fn field(path: &Path, field: impl Into<String>, message: impl Into<String>) -> ReadError {
        ReadError::Field { path: path.to_path_buf(), field: field.into(), message: message.into() }
    }
    pub fn format(path: &Path, message: impl Into<String>) -> ReadError {
        ReadError::Format { path: path.to_path_buf(), message: message.into() }
    }
}

/// Reports progress of long reads (bytes or slices done out of a total).
pub trait Progress {
    fn start(&self, _what: &str, _total: u64) {}
    fn advance(&self, _done: u64) {}
    fn finish(&self) {}
}

/// No progress output (tests, libraries).
pub struct Quiet;
impl Progress for Quiet {}

/// The file formats drr reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Nifti,
    Dicom,
    MetaImage,
    Nrrd,
}

/// The format of `path`: a directory is a DICOM series; otherwise by extension.
pub fn format_of(path: &Path) -> Result<Format, ReadError> {
    if path.is_dir() {
        return Ok(Format::Dicom);
    }
    let name = path.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    if name.ends_with(".nii") || name.ends_with(".nii.gz") {
        Ok(Format::Nifti)
    } else if name.ends_with(".mha") || name.ends_with(".mhd") {
        Ok(Format::MetaImage)
    } else if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        Ok(Format::Nrrd)
    } else if name.ends_with(".dcm") {
        Ok(Format::Dicom)
    } else {
        Err(ReadError::format(
            path,
            "unknown volume format (expected .nii, .nii.gz, .mha, .mhd, .nrrd, .nhdr or a DICOM directory)",
        ))
    }
}

/// Reads a volume, choosing the reader by [`format_of`].
pub fn read_volume(path: &Path, progress: &dyn Progress) -> Result<Volume, ReadError> {
    if !path.exists() {
        return Err(ReadError::io(path, "no such file or directory"));
    }
    match format_of(path)? {
        Format::Nifti => nifti::read(path, progress),
        Format::Dicom => dicom::read(path, progress),
        Format::MetaImage => metaimage::read(path, progress),
        Format::Nrrd => nrrd::read(path, progress),
    }
}
