//! Volume readers: NIfTI, DICOM series, MetaImage and NRRD, each to a [`Volume`] in world
//! (LPS, mm) coordinates with its direction cosines honoured; and writers for MetaImage and
//! NRRD, used by tests and to hand volumes to other tools.

pub mod dicom;
pub mod metaimage;
pub mod nifti;
pub mod nrrd;
mod raw;
mod sniff;

pub use sniff::Content;

use std::path::{Path, PathBuf};

use crate::volume::Volume;

/// Why a volume could not be read: always names the file and, where it applies, the header
/// field and the value found, or what the file looks like.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{}: {source}", .path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: field `{field}`: {message}", .path.display())]
    Field {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{}: {message}", .path.display())]
    Format { path: PathBuf, message: String },
    /// The file's content is not what its name says (or not a volume at all).
    #[error("{} is not {expected}: {found}", .path.display())]
    Content {
        path: PathBuf,
        /// What the name promised: `gzip-compressed`, `a NIfTI-1 file`, ...
        expected: String,
        found: Content,
    },
}

impl ReadError {
    pub fn io(path: &Path, source: std::io::Error) -> ReadError {
        ReadError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub fn field(path: &Path, field: impl Into<String>, message: impl Into<String>) -> ReadError {
        ReadError::Field {
            path: path.to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }
    pub fn format(path: &Path, message: impl Into<String>) -> ReadError {
        ReadError::Format {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
    /// The file this error is about.
    pub fn path(&self) -> &Path {
        match self {
            ReadError::Io { path, .. }
            | ReadError::Field { path, .. }
            | ReadError::Format { path, .. }
            | ReadError::Content { path, .. } => path,
        }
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
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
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

/// The format to read `path` as: by its extension ([`format_of`]), checked against its first
/// bytes ([`Content`]); a file whose extension drr does not know is read by its content. A file
/// whose content is clearly not what its name says is refused, saying what it looks like.
/// Content that is merely malformed (binary where a NIfTI header should be, text that is not a
/// header) is left to the reader, which names the field or line.
pub fn detect_format(path: &Path) -> Result<Format, ReadError> {
    // The operating system's own error (not found, permission denied), kept as the source.
    let meta = std::fs::metadata(path).map_err(|e| ReadError::io(path, e))?;
    if meta.is_dir() {
        return Ok(Format::Dicom);
    }
    let content = Content::of_file(path)?;
    let by_name = match format_of(path) {
        Ok(f) => f,
        Err(e) => {
            // An extension drr does not know: the content decides.
            if let Some(f) = content.format() {
                return Ok(f);
            }
            if content == Content::Gzip && nifti::is_gzipped_nifti(path) {
                return Ok(Format::Nifti);
            }
            let ReadError::Format { path, message } = e else {
                return Err(e);
            };
            return Err(ReadError::Format {
                message: format!("{message}; {content}"),
                path,
            });
        }
    };
    let gz = path
        .file_name()
        .is_some_and(|n| n.to_string_lossy().to_ascii_lowercase().ends_with(".gz"));
    let unknown = matches!(content, Content::Binary { .. });
    let text = matches!(content, Content::Text { .. });
    let (fits, expected) = match by_name {
        Format::Nifti if gz => (content == Content::Gzip, "gzip-compressed"),
        Format::Nifti => (
            matches!(content, Content::Nifti1 | Content::Nifti2) || unknown,
            "a NIfTI-1 file",
        ),
        Format::MetaImage => (
            matches!(content, Content::MetaImage { .. }) || text,
            "a MetaImage file",
        ),
        Format::Nrrd => (content == Content::Nrrd || text, "a NRRD file"),
        Format::Dicom => (content == Content::Dicom, "a DICOM file"),
    };
    if fits {
        Ok(by_name)
    } else {
        Err(ReadError::Content {
            path: path.to_path_buf(),
            expected: expected.to_string(),
            found: content,
        })
    }
}

/// Reads a volume, choosing the reader by [`detect_format`].
pub fn read_volume(path: &Path, progress: &dyn Progress) -> Result<Volume, ReadError> {
    match detect_format(path)? {
        Format::Nifti => nifti::read(path, progress),
        Format::Dicom => dicom::read(path, progress),
        Format::MetaImage => metaimage::read(path, progress),
        Format::Nrrd => nrrd::read(path, progress),
    }
}

/// A box of voxels: `[start, end)` per axis (x, y, z).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Region {
    pub start: [usize; 3],
    pub end: [usize; 3],
}

impl Region {
    /// No voxels.
    pub const EMPTY: Region = Region {
        start: [0; 3],
        end: [0; 3],
    };

    /// Every voxel of a grid of `dims`.
    pub fn all(dims: [usize; 3]) -> Region {
        Region {
            start: [0; 3],
            end: dims,
        }
    }

    pub fn is_empty(&self) -> bool {
        (0..3).any(|a| self.end[a] <= self.start[a])
    }

    pub fn voxels(&self) -> usize {
        if self.is_empty() {
            0
        } else {
            (0..3).map(|a| self.end[a] - self.start[a]).product()
        }
    }

    /// The smallest box holding both.
    pub fn union(&self, other: &Region) -> Region {
        match (self.is_empty(), other.is_empty()) {
            (true, _) => *other,
            (_, true) => *self,
            _ => Region {
                start: [0, 1, 2].map(|a| self.start[a].min(other.start[a])),
                end: [0, 1, 2].map(|a| self.end[a].max(other.end[a])),
            },
        }
    }

    /// Clipped to a grid of `dims`.
    pub fn clip(&self, dims: [usize; 3]) -> Region {
        Region {
            start: [0, 1, 2].map(|a| self.start[a].min(dims[a])),
            end: [0, 1, 2].map(|a| self.end[a].min(dims[a])),
        }
    }
}

/// A volume read for a region of it: only the region's voxels are read from disk where the
/// format allows it (uncompressed MetaImage and raw NRRD: the payload is read row run by row
/// run, seeking past the rest), the others are 0. Compressed payloads, NIfTI and DICOM are
/// read whole (`whole` says which happened).
pub struct PartRead {
    pub volume: Volume,
    /// Every voxel was read (the format cannot seek, or the region is the whole grid).
    pub whole: bool,
}

/// Reads `region` of the volume at `path` (see [`PartRead`]). With [`Region::EMPTY`] a
/// seekable format reads only its header: the grid, with every voxel 0 (the zeroed memory is
/// not touched, so it costs no resident memory until written).
pub fn read_volume_region(
    path: &Path,
    progress: &dyn Progress,
    region: &Region,
) -> Result<PartRead, ReadError> {
    let part = match detect_format(path)? {
        Format::MetaImage => metaimage::read_region(path, progress, Some(region))?,
        Format::Nrrd => nrrd::read_region(path, progress, Some(region))?,
        Format::Nifti | Format::Dicom => (read_volume(path, progress)?, true),
    };
    Ok(PartRead {
        volume: part.0,
        whole: part.1,
    })
}
