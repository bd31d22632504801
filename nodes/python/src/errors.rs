//! Every Rust error becomes a Python exception here, and only here:
//!
//! | Rust | Python |
//! |---|---|
//! | a graph file's problems (`GraphError::Invalid`) | `drr.GraphError` (a `ValueError`) with `.path`, `.line`, `.column`, `.problems` |
//! | bad values (`DrrError::Invalid`, `VolumeError`, `GeometryError`, a header field) | `ValueError` naming the field |
//! | files that cannot be read or written | `OSError` (`FileNotFoundError` for a missing one) with `.filename` |
//! | failures while planning or running (`Plan`, `Run`, `Devices`, `NoDeviceLeft`) | `drr.RenderError` (a `RuntimeError`) |
//!
//! The messages are the CLI's. The split follows the CLI's exit statuses: what `drr` exits 2
//! for (bad input) is a `ValueError` or `OSError`, what it exits 1 for is a `RenderError`.

use std::path::Path;

use drr::DrrError;
use drr::engine::GraphError as EngineGraphError;
use drr::io::ReadError;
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

/// The library's messages name the CLI's flags (`--sad`); Python's keywords are the Rust
/// field names (`sad_mm`). Until the library's errors carry the field, the flags are renamed
/// here.
const FLAG_TO_KEYWORD: &[(&str, &str)] = &[
    ("--sad", "sad_mm"),
    ("--sid", "sid_mm"),
    ("--detector-size", "detector_size_mm"),
    ("--dim", "dim"),
    ("--isocenter", "isocenter_mm"),
    ("--vup", "vup"),
    ("--nrm", "nrm"),
    ("--gantry-angle", "gantry_angle_deg"),
    ("--image-center", "image_center"),
    ("--step", "step"),
];

fn keywords(message: &str) -> String {
    let mut m = message.to_string();
    for (flag, kw) in FLAG_TO_KEYWORD {
        m = m.replace(flag, kw);
    }
    m
}

pub fn value_error(message: impl AsRef<str>) -> PyErr {
    PyValueError::new_err(keywords(message.as_ref()))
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

/// A missing file is ENOENT whatever the message says (the readers check before reading).
fn missing_or(path: &Path, message: String) -> PyErr {
    let errno = (!path.exists()).then_some(ENOENT);
    os_error(errno, message, &path.display().to_string())
}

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
    match &e {
        DrrError::Graph(g) => graph_error(py, g),
        DrrError::Invalid(_) | DrrError::Volume(_) => value_error(e.to_string()),
        DrrError::Io { path, message } => missing_or(Path::new(path), message.clone()),
        DrrError::Plan(_) | DrrError::Run(_) | DrrError::Devices(_) | DrrError::NoDeviceLeft(_) => {
            RenderError::new_err(e.to_string())
        }
    }
}

/// The Python exception for a volume that could not be read.
pub fn read_error(e: ReadError) -> PyErr {
    match &e {
        ReadError::Io { path, message } => missing_or(path, message.clone()),
        ReadError::Field { .. } | ReadError::Format { .. } => value_error(e.to_string()),
    }
}

pub fn geometry_error(e: drr::geometry::GeometryError) -> PyErr {
    value_error(e.to_string())
}
