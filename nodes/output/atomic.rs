//! The one atomic file writer. Every file drr writes (images, sidecars, volumes, traces, bench
//! reports) goes to a temporary name beside its target, is synced, and is renamed into place, so
//! a reader never sees a partial file and a failure never leaves one. Several files are written
//! all or nothing: every temporary is written before the first rename.

use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// A file that could not be written (`path` is the target, not its temporary).
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", .path.display())]
pub struct WriteError {
    pub path: PathBuf,
    #[source]
    pub source: io::Error,
}

impl WriteError {
    fn new(path: &Path, source: io::Error) -> WriteError {
        WriteError {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Files staged under temporary names beside their targets; [`AtomicFiles::commit`] renames
/// them into place, in the order staged. Dropped before that, it removes the temporaries and no
/// target changes.
#[derive(Default)]
pub struct AtomicFiles {
    /// (target, temporary), in order.
    staged: Vec<(PathBuf, PathBuf)>,
}

impl AtomicFiles {
    pub fn new() -> AtomicFiles {
        AtomicFiles::default()
    }

    /// Stages `path` with what `body` writes (buffered, then synced to disk).
    pub fn write(
        &mut self,
        path: &Path,
        body: impl FnOnce(&mut dyn Write) -> io::Result<()>,
    ) -> Result<(), WriteError> {
        let (temp, file) = create_temp(path)?;
        // Staged before writing, so a failure below removes it with the others.
        self.staged.push((path.to_path_buf(), temp));
        let written = (|| {
            let mut w = BufWriter::new(file);
            body(&mut w)?;
            w.into_inner().map_err(|e| e.into_error())?.sync_all()
        })();
        written.map_err(|e| WriteError::new(path, e))
    }

    /// Stages `path` with `bytes`.
    pub fn bytes(&mut self, path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
        self.write(path, |w| w.write_all(bytes))
    }

    /// Renames every staged file into place, in order (for a `.raw` and its `.mhd`, the data
    /// first, so a reader that finds the header finds its data). Should a rename fail, the
    /// files renamed before it are removed too, so a set is never left in part.
    pub fn commit(mut self) -> Result<(), WriteError> {
        let staged = std::mem::take(&mut self.staged);
        for (k, (path, temp)) in staged.iter().enumerate() {
            if let Err(e) = std::fs::rename(temp, path) {
                for (_, t) in &staged[k..] {
                    let _ = std::fs::remove_file(t);
                }
                for (done, _) in &staged[..k] {
                    let _ = std::fs::remove_file(done);
                }
                return Err(WriteError::new(path, e));
            }
        }
        Ok(())
    }
}

impl Drop for AtomicFiles {
    fn drop(&mut self) {
        for (_, temp) in &self.staged {
            let _ = std::fs::remove_file(temp);
        }
    }
}

/// A new temporary file beside `path`: `.name.tmpPID-N`, hidden, unique within this process
/// (the counter) and across processes (the pid; an existing name is skipped).
fn create_temp(path: &Path) -> Result<(PathBuf, File), WriteError> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| {
        WriteError::new(
            path,
            io::Error::new(io::ErrorKind::InvalidInput, "not a file name"),
        )
    })?;
    loop {
        let temp = dir.join(format!(
            ".{}.tmp{}-{}",
            name.to_string_lossy(),
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        ));
        match OpenOptions::new().write(true).create_new(true).open(&temp) {
            Ok(f) => return Ok((temp, f)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(WriteError::new(path, e)),
        }
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let mut files = AtomicFiles::new();
    files.bytes(path, bytes)?;
    files.commit()
}

/// Writes `path` atomically with what `body` writes, streamed (a volume need not be held
/// encoded in memory).
pub fn write_atomic_with(
    path: &Path,
    body: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> Result<(), WriteError> {
    let mut files = AtomicFiles::new();
    files.write(path, body)?;
    files.commit()
}

/// Writes every `(path, bytes)`, all of them or, on a failure, none.
pub fn write_atomic_all(files: &[(PathBuf, Vec<u8>)]) -> Result<(), WriteError> {
    let mut staged = AtomicFiles::new();
    for (path, bytes) in files {
        staged.bytes(path, bytes)?;
    }
    staged.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_set_is_written_whole_and_replaces_what_was_there() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.raw"), dir.path().join("a.mhd"));
        std::fs::write(&a, b"old").unwrap();
        write_atomic_all(&[(a.clone(), b"data".to_vec()), (b.clone(), b"head".to_vec())]).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"data");
        assert_eq!(std::fs::read(&b).unwrap(), b"head");
        assert_eq!(names(dir.path()), ["a.mhd", "a.raw"]);
    }

    #[test]
    fn a_failing_member_leaves_no_file_of_the_set() {
        let dir = tempfile::tempdir().unwrap();
        let ok = dir.path().join("ok.png");
        let bad = dir.path().join("missing/dir/x.png");
        let e = write_atomic_all(&[(ok.clone(), b"1".to_vec()), (bad.clone(), b"2".to_vec())])
            .unwrap_err();
        assert_eq!(e.path, bad);
        assert!(e.to_string().contains("missing/dir/x.png"), "{e}");
        assert!(names(dir.path()).is_empty(), "{:?}", names(dir.path()));
    }

    #[test]
    fn a_failing_stream_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.nrrd");
        std::fs::write(&path, b"old").unwrap();
        let e = write_atomic_with(&path, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("disk full"), "{e}");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(names(dir.path()), ["v.nrrd"]);
    }

    #[test]
    fn staged_files_dropped_uncommitted_change_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let mut files = AtomicFiles::new();
        files.bytes(&dir.path().join("t.json"), b"{}").unwrap();
        assert_eq!(names(dir.path()).len(), 1, "the temporary, hidden");
        drop(files);
        assert!(names(dir.path()).is_empty());
    }
}
