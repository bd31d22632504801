//! How a cluster step fails.

use super::fault::FaultKind;
use crate::render::DrrError;

#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error(
        "rank {rank} did not answer within {secs:.0} s while {what} (it may have died or hung)"
    )]
    Timeout {
        rank: usize,
        what: String,
        secs: f64,
    },
    #[error("rank {rank} ({host}) failed: {message}")]
    Peer {
        rank: usize,
        host: String,
        message: String,
    },
    #[error(transparent)]
    Local(#[from] DrrError),
    #[error("ranks disagree: {0}")]
    Mismatch(String),
    #[error("cluster message: {0}")]
    Protocol(String),
    /// The test hook stops this rank ([`FaultKind::Hang`] or [`FaultKind::Exit`]) at `frame`,
    /// before it sends anything: the caller acts it out (the CLI hangs or exits).
    #[error("fault injected at frame {frame}: this rank stops ({kind:?})")]
    Injected { kind: FaultKind, frame: u64 },
}

impl ClusterError {
    /// A rank did not answer: the others cannot go on (under MPI: abort the job).
    pub fn is_timeout(&self) -> bool {
        matches!(self, ClusterError::Timeout { .. })
    }
}
