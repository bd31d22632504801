//! What a file is by its first bytes, so that a volume whose name and content disagree is told
//! what it looks like ("ct.nii.gz is not gzip-compressed: it starts with text `ObjectType =
//! Image`, which looks like a MetaImage header") instead of the reader's first complaint.

use std::fmt;
use std::io::Read;
use std::path::Path;

use super::ReadError;

/// Bytes [`Content::of`] looks at: enough for the NIfTI-1 magic at byte 344.
pub const SNIFF_BYTES: usize = 352;

/// What a file's first bytes look like.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Content {
    Empty,
    /// gzip magic `1f 8b`.
    Gzip,
    /// `n+1\0` (or `ni1\0`, a header of a pair) at byte 344.
    Nifti1,
    /// `sizeof_hdr` 540 and `n+2\0` at byte 4.
    Nifti2,
    /// `DICM` at byte 128 (or at 0, written without a preamble).
    Dicom,
    /// A text line `NRRD000X`.
    Nrrd,
    /// Text whose first line is `Key = Value`; `start` is that line.
    MetaImage {
        start: String,
    },
    Zip,
    Png,
    Tiff,
    Npy,
    Pdf,
    Html {
        start: String,
    },
    /// Other text; `start` is its first non-blank line, cut short.
    Text {
        start: String,
    },
    /// Bytes none of the above; the first few.
    Binary {
        start: Vec<u8>,
    },
}

/// The first non-blank line of `bytes`, up to 40 characters.
fn first_line(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(bytes);
    let line = text
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("");
    let mut s: String = line.chars().take(40).collect();
    if line.chars().count() > 40 {
        s.push_str("...");
    }
    s
}

/// Text as people and tools write it: no NUL and few control characters in the first bytes.
fn is_text(bytes: &[u8]) -> bool {
    let valid = match std::str::from_utf8(bytes) {
        Ok(_) => true,
        // Cut inside a character at the end of the sniffed bytes.
        Err(e) => e.error_len().is_none(),
    };
    valid
        && !bytes
            .iter()
            .any(|&b| b == 0 || (b < 0x20 && !matches!(b, b'\n' | b'\r' | b'\t' | 0x0c)))
}

impl Content {
    /// What the first bytes of a file (at least [`SNIFF_BYTES`] of it, or all) look like.
    pub fn of(head: &[u8]) -> Content {
        let at =
            |offset: usize, magic: &[u8]| head.get(offset..offset + magic.len()) == Some(magic);
        if head.is_empty() {
            return Content::Empty;
        }
        if at(0, &[0x1f, 0x8b]) {
            return Content::Gzip;
        }
        if at(344, b"n+1\0") || at(344, b"ni1\0") {
            return Content::Nifti1;
        }
        if at(4, b"n+2\0") || at(4, b"ni2\0") {
            return Content::Nifti2;
        }
        if at(128, b"DICM") || at(0, b"DICM") {
            return Content::Dicom;
        }
        if at(0, b"PK\x03\x04") || at(0, b"PK\x05\x06") {
            return Content::Zip;
        }
        if at(0, b"\x89PNG\r\n\x1a\n") {
            return Content::Png;
        }
        if at(0, b"II*\0") || at(0, b"MM\0*") {
            return Content::Tiff;
        }
        if at(0, b"\x93NUMPY") {
            return Content::Npy;
        }
        if at(0, b"%PDF") {
            return Content::Pdf;
        }
        // Text headers are told by their first line: the binary data of an attached header
        // may follow within the sniffed bytes.
        let from = head
            .iter()
            .position(|b| !b.is_ascii_whitespace())
            .unwrap_or(head.len());
        let rest = &head[from..];
        let line = &rest[..rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len())];
        if is_text(line) {
            let start = first_line(line);
            let lower = start.to_ascii_lowercase();
            if line.len() >= 8 && line.starts_with(b"NRRD000") {
                return Content::Nrrd;
            }
            if lower.starts_with("<!doctype html") || lower.starts_with("<html") {
                return Content::Html { start };
            }
            let key_value = start.split_once('=').is_some_and(|(key, _)| {
                let key = key.trim();
                !key.is_empty() && key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            });
            if key_value {
                return Content::MetaImage { start };
            }
        }
        if !is_text(head) {
            return Content::Binary {
                start: head.iter().take(8).copied().collect(),
            };
        }
        let start = first_line(head);
        Content::Text { start }
    }

    /// The first [`SNIFF_BYTES`] of the file at `path`.
    pub fn of_file(path: &Path) -> Result<Content, ReadError> {
        let mut head = Vec::with_capacity(SNIFF_BYTES);
        std::fs::File::open(path)
            .and_then(|f| f.take(SNIFF_BYTES as u64).read_to_end(&mut head))
            .map_err(|e| ReadError::io(path, e))?;
        Ok(Content::of(&head))
    }

    /// What drr reads it as, if it is a volume format.
    pub fn format(&self) -> Option<super::Format> {
        match self {
            Content::Nifti1 | Content::Nifti2 => Some(super::Format::Nifti),
            Content::Dicom => Some(super::Format::Dicom),
            Content::MetaImage { .. } => Some(super::Format::MetaImage),
            Content::Nrrd => Some(super::Format::Nrrd),
            _ => None,
        }
    }
}

/// Reads as the end of "ct.nii.gz is not gzip-compressed: ...": what the file starts with,
/// and what that looks like.
impl fmt::Display for Content {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Content::Empty => write!(f, "it is empty"),
            Content::Gzip => write!(
                f,
                "it starts with the gzip magic 1f 8b, which looks like a gzip-compressed file"
            ),
            Content::Nifti1 => write!(
                f,
                "it has the NIfTI-1 magic at byte 344, which looks like an uncompressed NIfTI-1 file (.nii)"
            ),
            Content::Nifti2 => write!(
                f,
                "it has the NIfTI-2 magic at byte 4, which looks like a NIfTI-2 file"
            ),
            Content::Dicom => write!(
                f,
                "it has `DICM` at byte 128, which looks like a DICOM file (.dcm)"
            ),
            Content::Nrrd => write!(
                f,
                "it starts with `NRRD000`, which looks like a NRRD header"
            ),
            Content::MetaImage { start } => write!(
                f,
                "it starts with text `{start}`, which looks like a MetaImage header (.mha, .mhd)"
            ),
            Content::Zip => write!(
                f,
                "it starts with `PK`, which looks like a ZIP archive (unpack it first)"
            ),
            Content::Png => write!(f, "it starts with the PNG signature: it is a PNG image"),
            Content::Tiff => write!(
                f,
                "it starts with a TIFF byte-order mark: it is a TIFF image"
            ),
            Content::Npy => write!(f, "it starts with `\\x93NUMPY`: it is a NumPy array (.npy)"),
            Content::Pdf => write!(f, "it starts with `%PDF`: it is a PDF document"),
            Content::Html { start } => write!(
                f,
                "it starts with text `{start}`, which looks like an HTML page (a download that saved an error page?)"
            ),
            Content::Text { start } if start.is_empty() => {
                write!(f, "it holds only blank text")
            }
            Content::Text { start } => write!(
                f,
                "it starts with text `{start}`, which looks like plain text"
            ),
            Content::Binary { start } => {
                let hex: Vec<String> = start.iter().map(|b| format!("{b:02x}")).collect();
                write!(
                    f,
                    "it starts with bytes {}, which drr does not recognise",
                    hex.join(" ")
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nifti1() -> Vec<u8> {
        let mut b = vec![0u8; 352];
        b[..4].copy_from_slice(&348i32.to_le_bytes());
        b[344..348].copy_from_slice(b"n+1\0");
        b
    }

    #[test]
    fn magic_numbers_and_headers_are_recognised() {
        let mut dicom = [0u8; 200];
        dicom[128..132].copy_from_slice(b"DICM");
        let mut nifti2 = vec![0u8; 540];
        nifti2[..4].copy_from_slice(&540i32.to_le_bytes());
        nifti2[4..8].copy_from_slice(b"n+2\0");
        for (bytes, want) in [
            (&b""[..], Content::Empty),
            (&[0x1f, 0x8b, 8, 0][..], Content::Gzip),
            (&nifti1()[..], Content::Nifti1),
            (&nifti2[..], Content::Nifti2),
            (&dicom[..], Content::Dicom),
            (b"NRRD0004\ntype: float\n", Content::Nrrd),
            (b"PK\x03\x04\x14\0", Content::Zip),
            (b"\x89PNG\r\n\x1a\n\0\0", Content::Png),
            (b"II*\0\x08\0", Content::Tiff),
            (b"\x93NUMPY\x01\0", Content::Npy),
            (b"%PDF-1.7\n", Content::Pdf),
        ] {
            assert_eq!(Content::of(bytes), want, "{bytes:?}");
        }
        let meta = Content::of(b"\nObjectType = Image\nNDims = 3\n");
        assert_eq!(
            meta,
            Content::MetaImage {
                start: "ObjectType = Image".into()
            }
        );
        assert_eq!(meta.format(), Some(crate::io::Format::MetaImage));
        assert!(matches!(
            Content::of(b"<!DOCTYPE html>\n<html><body>Not found"),
            Content::Html { .. }
        ));
        assert!(matches!(
            Content::of(b"<html>\n<body>Not found"),
            Content::Html { .. }
        ));
        assert_eq!(
            Content::of(b"hello world\n"),
            Content::Text {
                start: "hello world".into()
            }
        );
        assert_eq!(
            Content::of(&[0, 1, 2, 3, 4, 5, 6, 7, 8, 9]),
            Content::Binary {
                start: vec![0, 1, 2, 3, 4, 5, 6, 7]
            }
        );
    }

    #[test]
    fn descriptions_say_what_the_file_looks_like() {
        let meta = Content::of(b"ObjectType = Image\n").to_string();
        assert_eq!(
            meta,
            "it starts with text `ObjectType = Image`, which looks like a MetaImage header (.mha, .mhd)"
        );
        assert!(Content::of(b"").to_string().contains("empty"));
        assert!(
            Content::of(b"PK\x03\x04")
                .to_string()
                .contains("ZIP archive")
        );
        assert!(Content::of(b"<html>").to_string().contains("HTML page"));
        assert!(Content::of(b"notes\n").to_string().contains("plain text"));
        let long = Content::of(&[b'a'; 100]).to_string();
        assert!(long.contains(&format!("`{}...`", "a".repeat(40))), "{long}");
        let bin = Content::of(&[0xde, 0xad, 0xbe, 0xef, 0]).to_string();
        assert!(bin.contains("de ad be ef 00"), "{bin}");
    }
}
