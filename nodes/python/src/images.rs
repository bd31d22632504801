//! `drr.write_image`: NumPy images to files with the library's writers (no Pillow needed).

use std::path::PathBuf;

use drr::{Image, ImageKind};
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{to_py, value_error};

/// Writes a float image (rows, cols), or a stack (N, rows, cols), the format following the
/// extension as `drr render -o` does: .png (16-bit, windowed to the image's [min, max], or
/// the stack's), .tif/.tiff and .pfm (float32), .npy (one file, the array's shape), .raw
/// (float32 + .mhd header). A stack in the other formats is one file per image: drr.png ->
/// drr0000.png, drr0001.png, ... Written atomically. Returns what was written.
#[pyfunction]
pub fn write_image(py: Python<'_>, path: PathBuf, image: &Bound<'_, PyAny>) -> PyResult<String> {
    let np = py.import("numpy")?;
    let kw = PyDict::new(py);
    kw.set_item("dtype", "float32")?;
    let a = np.call_method("ascontiguousarray", (image,), Some(&kw))?;
    let a = a.cast::<PyArrayDyn<f32>>()?;
    let shape = a.shape().to_vec();
    let ro = a.readonly();
    let data = ro
        .as_slice()
        .map_err(|e| value_error(format!("image: {e}")))?;
    let image = |k: usize, rows: usize, cols: usize| Image {
        rows,
        cols,
        kind: ImageKind::Other,
        window: None,
        data: data[k * rows * cols..(k + 1) * rows * cols].to_vec(),
    };
    let r = match shape[..] {
        [rows, cols] if rows > 0 && cols > 0 => {
            let one = image(0, rows, cols);
            py.detach(|| drr::output::write_image(&path, &one))
        }
        [n, rows, cols] if n > 0 && rows > 0 && cols > 0 => {
            let all: Vec<Image> = (0..n).map(|k| image(k, rows, cols)).collect();
            py.detach(|| drr::output::write_batch(&path, &all, &Default::default()))
        }
        _ => {
            return Err(value_error(format!(
                "image: expected a non-empty (rows, cols) or (N, rows, cols) array, got shape {shape:?}"
            )));
        }
    };
    r.map_err(|e| to_py(py, e))
}
