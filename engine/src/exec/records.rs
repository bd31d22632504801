//! What a run reports: each command's record (for traces and profiles), the frame a run
//! produced, and why a run failed.

use std::sync::Arc;

use serde::Serialize;

use crate::backend::{BackendError, DeviceTiming};
use crate::device::Queue;
use crate::mem::HostBuf;
use crate::node::{NodeError, Vocabulary};
use crate::schedule::{ScheduleError, Wait};

#[derive(Clone, Debug, thiserror::Error)]
pub enum RunError {
    #[error("{label} on {device}: {source}")]
    Device {
        label: String,
        device: String,
        source: BackendError,
    },
    #[error("{label} on host: {message}")]
    Host { label: String, message: String },
    #[error("{label} cancelled because {cause} failed")]
    Cancelled { label: String, cause: String },
    #[error("allocating {label} on {device}: {source}")]
    Alloc {
        label: String,
        device: String,
        source: BackendError,
    },
    #[error("recording {label}: {source}")]
    Record { label: String, source: NodeError },
    /// A node's check of what the frame produced failed (see [`Node::after_frame`]).
    #[error("{label} on {device}: {message}")]
    Check {
        label: String,
        device: String,
        message: String,
    },
    #[error(transparent)]
    Schedule(#[from] ScheduleError),
}

impl RunError {
    /// The failure behind a chain of cancellations.
    pub fn is_cancellation(&self) -> bool {
        matches!(self, RunError::Cancelled { .. })
    }
    pub fn backend_error(&self) -> Option<&BackendError> {
        match self {
            RunError::Device { source, .. } | RunError::Alloc { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// What happened to one command: for traces and profiles.
#[derive(Clone, Debug, Serialize)]
pub struct CommandRecord {
    pub step: usize,
    pub label: String,
    pub instance: usize,
    pub queue: Queue,
    pub what: String,
    pub bytes: usize,
    pub waits: Vec<Wait>,
    /// Host clock, ns since the executor started: when the command was handed to its queue
    /// (host commands: when they started) and when it was seen complete.
    pub host_enqueue_ns: u64,
    pub host_done_ns: u64,
    /// Device clock (OpenCL profiling or the simulated clock); None for host commands.
    pub device: Option<DeviceTiming>,
}

/// One rendered frame: the output bytes, what its producer said about them, and what every
/// command did.
pub struct Frame<V: Vocabulary> {
    pub output: HostBuf,
    /// Metadata the producer attached to the output (for a DRR, the image's shape).
    pub output_meta: Option<Arc<V::Meta>>,
    pub records: Vec<CommandRecord>,
    /// Host wall time from the start of recording to the output being ready.
    pub wall_ns: u64,
    pub started_ns: u64,
    /// Ran beside the frame submitted before it, on second copies of what frames write (see
    /// [`Session::submit`](super::Session::submit)).
    pub overlapped: bool,
}
