//! A cluster trace: every rank's frames and compositing spans in one Perfetto trace, each
//! rank's clock moved onto rank 0's.

use std::path::{Path, PathBuf};

use drr_engine::Backend;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::comm::SETUP_TIMEOUT;
use super::error::ClusterError;
use super::renderer::ClusterRenderer;
use super::transport::Transport;
use crate::render::DrrError;

/// A span of the cluster's own work on a rank, for its trace (its executor's clock).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct Span {
    pub(super) name: String,
    pub(super) frame: u64,
    pub(super) start_ns: u64,
    pub(super) end_ns: u64,
    pub(super) bytes: usize,
}

/// The Chrome thread of a rank's compositing spans (in its host process).
pub(super) const MPI_TID: u64 = 1_000_000;

impl<B: Backend, T: Transport> ClusterRenderer<B, T> {
    pub(super) fn span(&mut self, name: &str, start_ns: u64, bytes: usize) {
        let end_ns = self.renderer.session().executor().now_ns();
        if self.trace.is_some() {
            self.spans.push(Span {
                name: name.into(),
                frame: self.frames,
                start_ns,
                end_ns,
                bytes,
            });
        }
    }

    pub(super) fn now(&self) -> u64 {
        self.renderer.session().executor().now_ns()
    }

    /// Writes one Perfetto trace of every rank's frames (all ranks call it): each rank is a
    /// group of processes named `rank R (host)`, its host process has an `mpi` thread with the
    /// compositing spans, and every rank's clock is moved onto rank 0's. Rank 0 writes `path`
    /// and returns it.
    pub fn write_trace(&mut self, path: &Path) -> Result<Option<PathBuf>, ClusterError> {
        let me = self.comm.rank();
        let mut json = match &self.trace {
            Some(t) => t.to_chrome_json(),
            None => json!({"traceEvents": [], "otherData": {}}),
        };
        if let Some(events) = json["traceEvents"].as_array_mut() {
            events.push(json!({"ph": "M", "name": "thread_name", "pid": 1, "tid": MPI_TID, "args": {"name": "mpi"}}));
            events.push(
                json!({"ph": "M", "name": "thread_sort_index", "pid": 1, "tid": MPI_TID, "args": {"sort_index": 1}}),
            );
            for s in &self.spans {
                events.push(json!({
                    "ph": "X", "cat": "mpi", "name": s.name, "pid": 1, "tid": MPI_TID,
                    "ts": s.start_ns as f64 / 1000.0, "dur": (s.end_ns - s.start_ns) as f64 / 1000.0,
                    "args": {"frame": s.frame, "bytes": s.bytes, "rank": me},
                }));
            }
        }
        let bytes = serde_json::to_vec(&json).map_err(|e| ClusterError::Protocol(e.to_string()))?;
        let all = self.comm.all_gather(
            bytes,
            self.comm.timeout.max(SETUP_TIMEOUT),
            "collecting traces",
        )?;
        if me != 0 {
            return Ok(None);
        }
        let mut parts = Vec::new();
        for (r, b) in all.iter().enumerate() {
            let v: Value =
                serde_json::from_slice(b).map_err(|e| ClusterError::Protocol(e.to_string()))?;
            let host = self.ranks.get(r).map_or("?", |i| i.host.as_str());
            parts.push((
                format!("rank {r} ({host})"),
                self.offsets.get(r).map_or(0, |o| o.0),
                v,
            ));
        }
        let mut merged = drr_engine::trace::merge_chrome(&parts);
        merged["otherData"]["clock_offsets_to_rank0"] = json!(
            self.offsets
                .iter()
                .enumerate()
                .map(|(r, (o, e))| json!({"rank": r, "offset_ns": o, "error_bound_ns": e}))
                .collect::<Vec<_>>()
        );
        merged["otherData"]["clock_method"] = json!(
            "Cristian: ping-pong from rank 0 at setup; offset from the shortest of 5 round trips, error within half of it"
        );
        let out = serde_json::to_vec(&merged).map_err(|e| ClusterError::Protocol(e.to_string()))?;
        crate::output::write_atomic(path, &out).map_err(DrrError::from)?;
        Ok(Some(path.to_path_buf()))
    }
}
