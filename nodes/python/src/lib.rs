//! The Python package `drr`: a thin module over the Rust facade (volumes, views, renderer,
//! devices, image writing, registration). NumPy arrays in and out; the GIL released while devices work;
//! Rust errors mapped to Python exceptions once (errors.rs). Conventions: world coordinates
//! are DICOM patient coordinates (LPS, mm); volume arrays are indexed [z, y, x] (C order, as
//! SimpleITK's GetArrayFromImage); images are (rows, cols) with row 0 the detector's top row.

// `drr::DrrError` is the library's error, passed through as it is: its size is the library's.
#![allow(clippy::result_large_err)]

mod devices;
mod errors;
mod images;
mod register;
mod renderer;
mod views;
mod volume;

use pyo3::prelude::*;

#[pymodule]
#[pyo3(name = "_drr")]
mod drr_module {
    #[pymodule_export]
    use super::devices::{PyDevice, devices};
    #[pymodule_export]
    use super::errors::{GraphError, RenderError};
    #[pymodule_export]
    use super::images::write_image;
    #[pymodule_export]
    use super::register::{PyRegistrationResult, register};
    #[pymodule_export]
    use super::renderer::PyRenderer;
    #[pymodule_export]
    use super::views::{PyCamera, PyConeBeam, PyMatrix};
    #[pymodule_export]
    use super::volume::PyVolume;

    use pyo3::prelude::*;

    /// The built-in sort-last pipeline (graphs/default.ron), RON text.
    #[pymodule_export]
    const DEFAULT_GRAPH: &str = drr::DEFAULT_GRAPH;

    #[pymodule_init]
    fn init(m: &Bound<'_, PyModule>) -> PyResult<()> {
        m.add("__version__", env!("CARGO_PKG_VERSION"))?;
        super::errors::init(m)
    }
}
