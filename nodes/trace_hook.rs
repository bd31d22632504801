//! `DRR_TRACE=path`: a [`Renderer`](crate::Renderer) appends every frame it renders to a trace
//! and writes it (Chrome trace-event JSON, atomically) when dropped or on
//! [`Renderer::flush_trace`](crate::Renderer::flush_trace), so embedding apps get a Perfetto
//! trace without code changes. Every renderer rewrites the whole file: with several renderers
//! alive, the last one written wins.

use std::path::PathBuf;

use drr_engine::{Backend, Frame, Node, Session, Trace};

use crate::render::DrrError;

pub const TRACE_ENV: &str = "DRR_TRACE";

#[derive(Default)]
pub(crate) struct TraceHook {
    sink: Option<(PathBuf, Trace)>,
}

impl TraceHook {
    /// Enabled when `DRR_TRACE` names a path.
    pub(crate) fn from_env<B: Backend, N: Node>(session: &Session<B, N>) -> TraceHook {
        let sink = std::env::var_os(TRACE_ENV)
            .filter(|p| !p.is_empty())
            .map(|p| (PathBuf::from(p), Trace::for_session(session)));
        TraceHook { sink }
    }

    pub(crate) fn push(&mut self, frame: &Frame) {
        if let Some((_, trace)) = &mut self.sink {
            trace.push_frame(frame);
        }
    }

    /// Writes the trace so far; returns the path written, if tracing.
    pub(crate) fn flush(&self) -> Result<Option<PathBuf>, DrrError> {
        let Some((path, trace)) = &self.sink else {
            return Ok(None);
        };
        let bytes = trace.to_chrome_bytes().map_err(|e| DrrError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        crate::output::write_atomic(path, &bytes)?;
        Ok(Some(path.clone()))
    }
}

impl Drop for TraceHook {
    fn drop(&mut self) {
        // Nowhere to return an error from a drop: say it, as the file will be missing.
        if let Err(e) = self.flush() {
            eprintln!("drr: {TRACE_ENV}: {e}");
        }
    }
}
