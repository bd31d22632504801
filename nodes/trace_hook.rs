//! `DRR_TRACE=path`: a [`Renderer`](crate::Renderer) appends every frame it renders to a trace
//! that starts with the session's setup, and writes it (Chrome trace-event JSON, atomically)
//! when dropped or on [`Renderer::flush_trace`](crate::Renderer::flush_trace), with the kernel
//! builds seen by then, so embedding apps get a Perfetto trace without code changes. Every
//! renderer rewrites the whole file: with several renderers alive, the last one written wins.

use std::path::PathBuf;

use drr_engine::{Backend, Frame, Node, Session, Trace};

use crate::render::DrrError;
use crate::vocab::Drr;

pub const TRACE_ENV: &str = "DRR_TRACE";

struct Sink {
    path: PathBuf,
    trace: Trace,
    /// Adds the programs built since the trace began (kernels are built when they first run).
    push_builds: Box<dyn Fn(&mut Trace) + Send + Sync>,
}

#[derive(Default)]
pub(crate) struct TraceHook {
    sink: Option<Sink>,
}

impl TraceHook {
    /// Enabled when `DRR_TRACE` names a path.
    pub(crate) fn from_env<B: Backend, N: Node>(session: &Session<B, N>) -> TraceHook {
        let sink = std::env::var_os(TRACE_ENV)
            .filter(|p| !p.is_empty())
            .map(|p| {
                let exec = session.executor().clone();
                Sink {
                    path: PathBuf::from(p),
                    trace: Trace::with_setup(session),
                    push_builds: Box::new(move |t| t.push_builds(&exec)),
                }
            });
        TraceHook { sink }
    }

    pub(crate) fn push(&mut self, frame: &Frame<Drr>) {
        if let Some(s) = &mut self.sink {
            s.trace.push_frame(frame);
        }
    }

    /// Writes the trace so far; returns the path written, if tracing.
    pub(crate) fn flush(&self) -> Result<Option<PathBuf>, DrrError> {
        let Some(s) = &self.sink else {
            return Ok(None);
        };
        let mut trace = s.trace.clone();
        (s.push_builds)(&mut trace);
        let bytes = trace
            .to_chrome_bytes()
            .map_err(|e| crate::output::OutputError::Encode {
                path: s.path.clone(),
                format: "Chrome trace JSON",
                source: Box::new(e),
            })?;
        crate::output::write_atomic(&s.path, &bytes)?;
        Ok(Some(s.path.clone()))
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
