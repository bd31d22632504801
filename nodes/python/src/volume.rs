//! `drr.Volume`: a CT volume in the world (LPS, mm), from a file, a NumPy array or the built-in
//! phantom.
//!
//! Axis order: drr stores voxel (x, y, z) at `x + nx * (y + ny * z)`, which is exactly the
//! memory of a C-order NumPy array indexed `[z, y, x]` (SimpleITK's `GetArrayFromImage`). A
//! float32 array in that layout is lent to drr, not copied; any other dtype or layout is
//! converted by NumPy into one new float32 array, which is then lent (the one copy).

use std::any::Any;
use std::path::PathBuf;
use std::sync::Arc;

use drr::volume::{Units, Voxels};
use numpy::ndarray::ArrayView3;
use numpy::{PyArray3, PyArrayDescrMethods, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{read_error, to_py, value_error};

/// Reads `n` floats from a sequence (list, tuple, NumPy array), naming `field` when it is not.
pub fn floats<const N: usize>(obj: &Bound<'_, PyAny>, field: &str) -> PyResult<[f64; N]> {
    let bad = || value_error(format!("{field}: expected {N} numbers"));
    let mut out = [0.0; N];
    let mut k = 0;
    for item in obj.try_iter().map_err(|_| bad())? {
        let v: f64 = item?.extract().map_err(|_| bad())?;
        if k == N {
            return Err(bad());
        }
        out[k] = v;
        k += 1;
    }
    if k != N {
        return Err(bad());
    }
    Ok(out)
}

/// A 3x3 matrix from 3 rows or 9 numbers in row order (SimpleITK's `GetDirection()`).
pub fn matrix3(obj: &Bound<'_, PyAny>, field: &str) -> PyResult<[[f64; 3]; 3]> {
    if let Ok(flat) = floats::<9>(obj, field) {
        return Ok([
            [flat[0], flat[1], flat[2]],
            [flat[3], flat[4], flat[5]],
            [flat[6], flat[7], flat[8]],
        ]);
    }
    let bad = || {
        value_error(format!(
            "{field}: expected a 3x3 matrix (3 rows or 9 numbers)"
        ))
    };
    let rows: Vec<Bound<'_, PyAny>> = obj
        .try_iter()
        .map_err(|_| bad())?
        .collect::<PyResult<_>>()?;
    if rows.len() != 3 {
        return Err(bad());
    }
    let mut m = [[0.0; 3]; 3];
    for (r, row) in rows.iter().enumerate() {
        m[r] = floats::<3>(row, field).map_err(|_| bad())?;
    }
    Ok(m)
}

fn units_of(s: &str) -> PyResult<Units> {
    match s.to_ascii_lowercase().as_str() {
        "hu" => Ok(Units::Hounsfield),
        "mu" => Ok(Units::MuPerMm),
        _ => Err(value_error(format!(
            "units: \"{s}\" is neither \"hu\" (Hounsfield units) nor \"mu\" (attenuation, 1/mm)"
        ))),
    }
}

fn units_name(u: Units) -> &'static str {
    match u {
        Units::Hounsfield => "hu",
        Units::MuPerMm => "mu",
    }
}

/// Keeps a NumPy array alive for the voxels lent from it. Dropped without the interpreter
/// (on a drr worker thread), PyO3 defers the reference count until it next holds it.
struct LentArray(#[allow(dead_code)] Py<PyAny>);

/// The dtypes drr takes: integers and floats of up to 64 bits (drr stores float32).
fn accepted(kind: u8, size: usize) -> bool {
    matches!((kind, size), (b'i' | b'u', 1 | 2 | 4 | 8) | (b'f', 4 | 8))
}

/// A CT volume: voxel values on a grid placed in the world (DICOM patient coordinates, LPS,
/// millimetres). Immutable; shared (not copied) by every renderer made from it. Arrays in and
/// out are indexed [z, y, x] (`shape`); `dims`, `spacing_mm` and `origin_mm` are (x, y, z).
#[pyclass(name = "Volume", module = "drr", frozen)]
pub struct PyVolume {
    pub inner: Arc<drr::Volume>,
}

#[pymethods]
impl PyVolume {
    /// Reads a volume: NIfTI (.nii, .nii.gz), a DICOM series directory (or one .dcm file),
    /// MetaImage (.mha, .mhd) or NRRD (.nrrd, .nhdr), with its orientation honoured.
    #[staticmethod]
    fn read(py: Python<'_>, path: PathBuf) -> PyResult<PyVolume> {
        let v = py
            .detach(|| drr::io::read_volume(&path, &drr::io::Quiet))
            .map_err(read_error)?;
        Ok(PyVolume { inner: Arc::new(v) })
    }

    /// The built-in thorax phantom (HU) on a grid of `dims` = (x, y, z) voxels covering
    /// `extent_mm` = (x, y, z) mm (default 400 x 400 x 330), centred on the world origin. The
    /// anatomy keeps its size in mm: a larger field holds more air around it (drr bench's
    /// throughput scene is (500, 500, 400)).
    #[staticmethod]
    #[pyo3(signature = (dims, extent_mm=None))]
    fn phantom(
        py: Python<'_>,
        dims: (usize, usize, usize),
        extent_mm: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyVolume> {
        let dims = [dims.0, dims.1, dims.2];
        drr::phantom::check_dims(dims).map_err(|e| value_error(format!("dims: {e}")))?;
        let extent = match extent_mm.filter(|e| !e.is_none()) {
            None => None,
            Some(e) => {
                let e = floats::<3>(e, "extent_mm (x, y, z)")?;
                if let Some(k) = e.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
                    return Err(value_error(format!(
                        "extent_mm[{k}]: {} must be positive and finite",
                        e[k]
                    )));
                }
                Some(e)
            }
        };
        let v = py.detach(|| match extent {
            Some(e) => drr::phantom::thorax_in(dims, e),
            None => drr::phantom::thorax(dims),
        });
        Ok(PyVolume { inner: Arc::new(v) })
    }

    /// drr bench's CT-like volume (HU) on a grid of `dims` = (x, y, z) voxels: the thorax
    /// phantom over a 340 x 340 mm field with `dims[2]` slices of 2.5 mm, plus +-15 HU of
    /// deterministic noise (a hash of the voxel index), as `drr bench --only register
    /// --register-cases ct` registers it (512 x 512 x 133 there).
    #[staticmethod]
    fn ct_like(py: Python<'_>, dims: (usize, usize, usize)) -> PyResult<PyVolume> {
        let dims = [dims.0, dims.1, dims.2];
        drr::phantom::check_dims(dims).map_err(|e| value_error(format!("dims: {e}")))?;
        let v = py.detach(|| drr::phantom::ct_like(dims));
        Ok(PyVolume { inner: Arc::new(v) })
    }

    /// A volume over a 3-D NumPy array.
    ///
    /// - `array` is indexed [z, y, x] (C order, SimpleITK's GetArrayFromImage), or [x, y, z]
    ///   with axis_order="xyz" (nibabel's get_fdata(); the same as passing `array.T`).
    /// - `spacing_mm` and `origin_mm` are (x, y, z); `origin_mm` is the world (LPS) position of
    ///   the centre of voxel (0, 0, 0). `direction`: the 3x3 whose columns are the world
    ///   directions of the x, y, z index axes, as 3 rows or 9 numbers in row order
    ///   (SimpleITK's GetDirection); default identity.
    /// - `units`: "hu" (Hounsfield units) or "mu" (attenuation, 1/mm, rendered as it is).
    /// - dtypes: int8..int64, uint8..uint64, float32, float64; drr stores float32.
    ///
    /// Copies: a float32 array whose [z, y, x] view is C-contiguous is lent to drr, not copied
    /// (the Volume keeps the array alive; writing into it afterwards changes the volume: pass
    /// copy=True for a private copy). Any other dtype or layout is converted by NumPy into one
    /// new float32 array, the one copy.
    #[staticmethod]
    #[pyo3(signature = (array, spacing_mm, origin_mm=None, direction=None, units="hu", axis_order="zyx", copy=false))]
    #[allow(clippy::too_many_arguments)]
    fn from_numpy(
        py: Python<'_>,
        array: &Bound<'_, PyAny>,
        spacing_mm: &Bound<'_, PyAny>,
        origin_mm: Option<&Bound<'_, PyAny>>,
        direction: Option<&Bound<'_, PyAny>>,
        units: &str,
        axis_order: &str,
        copy: bool,
    ) -> PyResult<PyVolume> {
        let spacing_mm = floats::<3>(spacing_mm, "spacing_mm")?;
        let origin_mm = match origin_mm {
            Some(o) => floats::<3>(o, "origin_mm")?,
            None => [0.0; 3],
        };
        let direction = match direction {
            Some(d) => matrix3(d, "direction")?,
            None => drr::Volume::identity_direction(),
        };
        let units = units_of(units)?;
        let arr = array.cast::<PyUntypedArray>().map_err(|_| {
            PyTypeError::new_err(format!(
                "array: expected a numpy.ndarray, got {}",
                array
                    .get_type()
                    .name()
                    .map_or("?".into(), |n| n.to_string())
            ))
        })?;
        if arr.ndim() != 3 {
            return Err(value_error(format!(
                "array: expected 3 dimensions (z, y, x), got shape {:?}",
                arr.shape()
            )));
        }
        let dtype = arr.dtype();
        if !accepted(dtype.kind(), dtype.itemsize()) {
            return Err(PyTypeError::new_err(format!(
                "array: dtype {} is not a number drr reads (int8 to int64, uint8 to uint64, float32, float64)",
                dtype.str()?
            )));
        }
        // (x, y, z) indexing (nibabel's get_fdata()) is the transpose: a view, and C-contiguous
        // exactly when the array is Fortran-contiguous, as nibabel's are.
        let mut a = arr.clone().into_any();
        match axis_order {
            "zyx" => {}
            "xyz" => a = a.getattr("T")?,
            other => {
                return Err(value_error(format!(
                    "axis_order: \"{other}\" is neither \"zyx\" (numpy, SimpleITK) nor \"xyz\" (nibabel)"
                )));
            }
        }
        let lendable = a
            .cast::<PyArray3<f32>>()
            .is_ok_and(|f| f.is_c_contiguous() && f.is_aligned());
        if copy || !lendable {
            // One pass in NumPy: the conversion to float32 is the copy.
            let np = py.import("numpy")?;
            let kw = PyDict::new(py);
            kw.set_item("dtype", "float32")?;
            kw.set_item("order", "C")?;
            kw.set_item("copy", true)?;
            a = np.call_method("array", (a,), Some(&kw))?;
        }
        let f = a.cast::<PyArray3<f32>>()?;
        let shape = f.shape();
        let dims = [shape[2], shape[1], shape[0]];
        let (ptr, len) = (f.data() as *const f32, f.len());
        let owner: Arc<dyn Any + Send + Sync> = Arc::new(LentArray(f.clone().unbind().into_any()));
        // SAFETY: `owner` holds the array, whose C-contiguous, aligned buffer of `len` floats
        // lives as long as it does; drr only reads it (writing to it from Python meanwhile is
        // the caller's race, as the docs say).
        let voxels = unsafe { Voxels::lent(owner, ptr, len) };
        let v = py
            .detach(|| {
                drr::Volume::with_voxels(dims, spacing_mm, origin_mm, direction, units, voxels)
            })
            .map_err(|e| to_py(py, e.into()))?;
        Ok(PyVolume { inner: Arc::new(v) })
    }

    /// The voxels as a read-only float32 array indexed [z, y, x], sharing drr's memory.
    fn to_numpy<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let v = &slf.get().inner;
        let [x, y, z] = v.dims;
        let data = v.data.as_slice();
        // SAFETY: `data` holds x*y*z floats in C order of (z, y, x); the array's base is this
        // Volume, which keeps them alive, and the array is made read-only below.
        let arr = unsafe {
            let view = ArrayView3::from_shape_ptr((z, y, x), data.as_ptr());
            PyArray3::borrow_from_array(&view, slf.clone().into_any())
        };
        let kw = PyDict::new(slf.py());
        kw.set_item("write", false)?;
        arr.call_method("setflags", (), Some(&kw))?;
        Ok(arr)
    }

    /// Writes the volume as MetaImage (.mha, .mhd) or NRRD (.nrrd, .nhdr), float32.
    #[pyo3(signature = (path, compress=false))]
    fn write(&self, py: Python<'_>, path: PathBuf, compress: bool) -> PyResult<()> {
        let v = self.inner.clone();
        let name = path.to_string_lossy().to_ascii_lowercase();
        let nrrd = name.ends_with(".nrrd") || name.ends_with(".nhdr");
        if !(nrrd || name.ends_with(".mha") || name.ends_with(".mhd")) {
            return Err(value_error(format!(
                "{}: Volume.write takes .mha, .mhd, .nrrd or .nhdr",
                path.display()
            )));
        }
        py.detach(|| {
            if nrrd {
                drr::io::nrrd::write(&path, &v, compress)
            } else {
                drr::io::metaimage::write(&path, &v, compress)
            }
        })
        .map_err(|e| to_py(py, e.into()))
    }

    /// (z, y, x): the shape of `to_numpy()`.
    #[getter]
    fn shape(&self) -> (usize, usize, usize) {
        let d = self.inner.dims;
        (d[2], d[1], d[0])
    }

    /// (x, y, z) voxels, as the Rust API and volume files count them.
    #[getter]
    fn dims(&self) -> (usize, usize, usize) {
        let d = self.inner.dims;
        (d[0], d[1], d[2])
    }

    /// Voxel spacing (x, y, z), mm.
    #[getter]
    fn spacing_mm(&self) -> (f64, f64, f64) {
        let s = self.inner.spacing_mm;
        (s[0], s[1], s[2])
    }

    /// World (LPS) position of the centre of voxel (0, 0, 0), mm.
    #[getter]
    fn origin_mm(&self) -> (f64, f64, f64) {
        let o = self.inner.origin_mm;
        (o[0], o[1], o[2])
    }

    /// 3x3 rows; the columns are the world (LPS) directions of the x, y and z index axes.
    #[getter]
    fn direction(&self) -> [[f64; 3]; 3] {
        self.inner.direction
    }

    /// World (LPS) position of the volume's centre, mm: what poses rotate about.
    #[getter]
    fn centre_mm(&self) -> (f64, f64, f64) {
        let c = self.inner.centre_mm();
        (c[0], c[1], c[2])
    }

    /// "hu" (Hounsfield units) or "mu" (attenuation, 1/mm).
    #[getter]
    fn units(&self) -> &'static str {
        units_name(self.inner.units)
    }

    fn __repr__(&self) -> String {
        let v = &self.inner;
        let d = v.dims;
        let s = v.spacing_mm;
        let c = v.centre_mm();
        format!(
            "drr.Volume(dims=({}, {}, {}), spacing_mm=({}, {}, {}), centre_mm=({:.1}, {:.1}, {:.1}), units=\"{}\")",
            d[0],
            d[1],
            d[2],
            s[0],
            s[1],
            s[2],
            c[0],
            c[1],
            c[2],
            units_name(v.units)
        )
    }
}
