//! Traces and per-node profiles of executed frames.
//!
//! A [`Trace`] turns frames' [`CommandRecord`]s and the [`Plan`] into typed [`TraceEvent`]s.
//! As in timely-dataflow's logging, what is fixed is described once (the backend and its clock,
//! each device, each queue, each node instance) and later events refer to it by id, so a long
//! trace repeats no labels. [`Trace::to_chrome_json`] writes the Chrome trace-event format,
//! which Perfetto (ui.perfetto.dev) and chrome://tracing open: one process per device plus one
//! for the host, one thread per command queue, one complete event per command, flow arrows for
//! cross-queue waits, and a span per frame.
//!
//! [`profile`] sums the same records per node and device, for a table of where frame time goes.

mod chrome;
mod clock;
mod events;
mod merge;
mod profile;

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

pub use chrome::chrome_json;
pub use clock::{ALIGNMENT_METHOD, ClockOffset, DeviceClock, clock_offsets};
pub use events::{DependencyKind, QueueId, Trace, TraceEvent, kernel_name, node_name};
pub use merge::merge_chrome;
pub use profile::{DeviceProfile, FrameRecords, Profile, ProfileRow, profile};

#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("encoding the trace: {0}")]
    Json(#[from] serde_json::Error),
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TraceError> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let io = |source| TraceError::Io {
        path: path.display().to_string(),
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file name",
        ))
    })?;
    let tmp = dir.join(format!(
        ".{}.tmp{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}
