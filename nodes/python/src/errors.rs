//! Every Rust error becomes a Python exception here, and only here:
//!
//! | Rust | Python |
//! |---|---|
//! | a graph file's problems (`GraphError::Invalid`) | `drr.GraphError` (a `ValueError`) with `.path`, `.line`, `.column`, `.problems` |
//! | files that cannot be read or written (`Read`, `Io`, `Output(Write)`, `System`) | `OSError` (`FileNotFoundError` for a missing one) with `.filename` |
//! | other bad input (`DrrError::is_bad_input`: values, options, registrations) | `ValueError` naming the field |
//! | failures while planning or running (the rest) | `drr.RenderError` (a `RuntimeError`) |
//!
//! The messages are the library's, which name fields as the Python keywords do (`sad_mm`).
//! The split is the CLI's: `DrrError::is_bad_input` (what `drr` exits 2 for) is a
//! `ValueError` (or an `OSError` for a file), the rest, what it exits 1 for, a `RenderError`.

use drr::DrrError;
use drr::engine::GraphError as EngineGraphError;
use drr::io::ReadError;
use drr::output::OutputError;
use drr::register::RegisterError;
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

pyo3::create_exception!(
    drr,
    GraphError,
    PyValueError,
    "A pipeline graph (RON) that cannot be used: `path`, `line` and `column` of its first \
     problem (None where unknown) and `problems`, a list of (line, column, message) for all."
);
pyo3::create_exception!(
    drr,
    RenderError,
    PyRuntimeError,
    "Planning or rendering failed on the devices (out of memory everywhere, a device lost, \
     no OpenCL runtime)."
);

/// The class attributes that `GraphError`s raised from Python (without them) still answer.
pub fn init(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    let ge = py.get_type::<GraphError>();
    for name in ["path", "line", "column"] {
        ge.setattr(name, py.None())?;
    }
    ge.setattr("problems", pyo3::types::PyList::empty(py))?;
    Ok(())
}

pub fn value_error(message: impl AsRef<str>) -> PyErr {
    PyValueError::new_err(message.as_ref().to_string())
}

/// An `OSError(errno, message, filename)`: Python picks the subclass from errno
/// (`FileNotFoundError` for ENOENT).
fn os_error(errno: Option<i32>, message: String, path: &str) -> PyErr {
    match errno {
        Some(n) => PyOSError::new_err((n, message, path.to_string())),
        None => PyOSError::new_err((message, path.to_string())),
    }
}

const ENOENT: i32 = 2;

fn graph_error(py: Python<'_>, e: &EngineGraphError) -> PyErr {
    let (file, problems) = match e {
        EngineGraphError::Io { file, source } => {
            return os_error(source.raw_os_error(), source.to_string(), file);
        }
        EngineGraphError::Invalid { file, problems } => (file, problems),
    };
    let err = GraphError::new_err(e.to_string());
    let value = err.value(py);
    let first = problems.first().and_then(|p| p.pos);
    let list: Vec<(Option<usize>, Option<usize>, String)> = problems
        .iter()
        .map(|p| {
            (
                p.pos.map(|x| x.line),
                p.pos.map(|x| x.col),
                p.message.clone(),
            )
        })
        .collect();
    // Setting attributes on a fresh exception instance cannot fail but for memory.
    let _ = value.setattr("path", file);
    let _ = value.setattr("line", first.map(|p| p.line));
    let _ = value.setattr("column", first.map(|p| p.col));
    let _ = value.setattr("problems", list);
    err
}

/// The Python exception for a library error.
pub fn to_py(py: Python<'_>, e: DrrError) -> PyErr {
    // A registration's failed render is that render's error.
    let e = match e {
        DrrError::Register(r) => match *r {
            RegisterError::Render(inner) => return to_py(py, inner),
            r => DrrError::Register(Box::new(r)),
        },
        e => e,
    };
    match &e {
        DrrError::Graph(g) => graph_error(py, g),
        DrrError::Read(r) => read_error_ref(r),
        DrrError::Io { path, source } => os_error(
            source.raw_os_error(),
            e.to_string(),
            &path.display().to_string(),
        ),
        DrrError::Output(OutputError::Write(w)) => os_error(
            w.source.raw_os_error(),
            e.to_string(),
            &w.path.display().to_string(),
        ),
        DrrError::System { source, .. } => {
            PyOSError::new_err((source.raw_os_error().unwrap_or(0), e.to_string()))
        }
        _ if e.is_bad_input() => value_error(e.to_string()),
        _ => RenderError::new_err(e.to_string()),
    }
}

fn read_error_ref(e: &ReadError) -> PyErr {
    match e {
        ReadError::Io { path, source } => {
            let errno = source.raw_os_error().or((!path.exists()).then_some(ENOENT));
            os_error(errno, e.to_string(), &path.display().to_string())
        }
        _ => value_error(e.to_string()),
    }
}

/// The Python exception for a volume or image that could not be read.
pub fn read_error(e: ReadError) -> PyErr {
    read_error_ref(&e)
}

pub fn geometry_error(e: drr::geometry::GeometryError) -> PyErr {
    value_error(e.to_string())
}
