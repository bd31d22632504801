//! Traces and per-node profiles of executed frames.
//!
//! A [`Trace`] turns frames' [`CommandRecord`]s and the [`Plan`] into typed [`TraceEvent`]s.
//! As in timely-dataflow's logging, what is fixed is described once (the backend and its clock,
//! each device, each queue, each node instance) and later events refer to it by id, so a long
//! trace repeats no labels. [`Trace::to_chrome_json`] writes the Chrome trace-event format,
//! which Perfetto (ui.perfetto.dev) and chrome://tracing open: one process per device plus one
//! for the host, one thread per command queue, one complete event per command, flow arrows for
//! cross-queue waits, and a span per frame. A session's setup (its uploads and pre-filters,
//! [`Trace::push_setup`]) and the programs the backend built ([`Trace::push_builds`]) go in the
//! same layout, before the frames.
//!
//! [`profile`] sums the same records per node and device, for a table of where frame time goes.
//!
//! Tracing returns data ([`Trace::to_chrome_json`], [`Trace::to_chrome_bytes`],
//! [`merge_chrome`]); where the bytes go is the caller's choice.

mod chrome;
mod clock;
mod events;
mod merge;
mod profile;

pub use chrome::chrome_json;
pub use clock::{ALIGNMENT_METHOD, ClockOffset, DeviceClock, clock_offsets};
pub use events::{
    DependencyKind, FrameRecords, QueueId, Trace, TraceEvent, kernel_name, node_name,
};
pub use merge::merge_chrome;
pub use profile::{DeviceProfile, Profile, ProfileRow, SetupProfile, profile};

/// What a command ran for: a session's setup (once, or every frame when streamed, then as part
/// of the frame) or a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub enum Phase {
    Setup,
    Frame,
}

/// Why a trace could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("encoding the trace: {0}")]
    Json(#[from] serde_json::Error),
}
