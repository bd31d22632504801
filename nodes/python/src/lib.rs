//! The Python package `drr`: a thin module over the Rust facade (volumes, views, renderer,
//! devices, image writing). NumPy arrays in and out; the GIL released while devices work;
//! Rust errors mapped to Python exceptions once (errors.rs). Conventions: world coordinates
//! are DICOM patient coordinates (LPS, mm); volume arrays are indexed [z, y, x] (C order, as
//! SimpleITK's GetArrayFromImage); images are (rows, cols) with row 0 the detector's top row.

mod devices;
mod errors;
mod images;
mod renderer;
mod views;
mod volume;

use pyo3::prelude::*;

/// 2D/3D registration (issue 19) has its slot here: `drr.register(renderer, targets, ...)`
/// once `drr::register` lands in the library. Until then it says so.
#[pyfunction]
#[pyo3(signature = (*_args, **_kwargs))]
fn register(
    _args: &Bound<'_, pyo3::types::PyTuple>,
    _kwargs: Option<&Bound<'_, pyo3::types::PyDict>>,
) -> PyResult<()> {
    Err(pyo3::exceptions::PyNotImplementedError::new_err(
        "drr.register: 2D/3D registration (issue 19) is not in this build of the Python package yet; render candidate poses with Renderer.render_batch(view, poses) meanwhile",
    ))
}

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
    use super::register;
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
