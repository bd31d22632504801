//! Views: where the source and detector are. `drr.ConeBeam` (plastimatch's parameters, as the
//! CLI's flags), `drr.Camera` (a pinhole K [R | t]) and `drr.Matrix` (a 3x4 projection matrix),
//! each becoming the library's `Projection` once, when made.

use drr::Projection;
use numpy::ndarray::Array2;
use numpy::{PyArray2, ToPyArray};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;

use crate::errors::{geometry_error, value_error};
use crate::volume::{floats, matrix3};

fn dim_of(dim: (usize, usize)) -> PyResult<[usize; 2]> {
    if dim.0 == 0 || dim.1 == 0 {
        return Err(value_error(format!(
            "dim: {dim:?} has no pixels (rows and cols must be at least 1)"
        )));
    }
    Ok([dim.0, dim.1])
}

/// What every view class shares: the projection and the methods on it.
fn matrix_of<'py>(py: Python<'py>, p: &Projection) -> Option<Bound<'py, PyArray2<f64>>> {
    p.matrix().map(|m| {
        let a = Array2::from_shape_fn((3, 4), |(r, c)| m[r][c]);
        a.to_pyarray(py)
    })
}

fn geometry_of(py: Python<'_>, p: &Projection) -> PyResult<Py<PyAny>> {
    let json = p.sidecar().to_string();
    Ok(py.import("json")?.call_method1("loads", (json,))?.unbind())
}

/// The projection of a view object, or a TypeError.
pub fn projection_of(view: &Bound<'_, PyAny>) -> PyResult<Projection> {
    if let Ok(c) = view.cast::<PyConeBeam>() {
        return Ok(c.get().projection);
    }
    if let Ok(c) = view.cast::<PyCamera>() {
        return Ok(c.get().projection);
    }
    if let Ok(m) = view.cast::<PyMatrix>() {
        return Ok(m.get().projection);
    }
    Err(PyTypeError::new_err(format!(
        "view: expected drr.ConeBeam, drr.Camera or drr.Matrix, got {}",
        view.get_type().name().map_or("?".into(), |n| n.to_string())
    )))
}

/// A cone-beam (or parallel-beam) view by plastimatch's `drr` parameters, as `drr render`'s
/// flags. Distances in mm, angles in degrees, points in world (LPS) mm; `dim` and
/// `detector_size_mm` are (rows, cols); `image_center` is the (row, col) pixel the central
/// ray hits (default: the detector centre). Gantry 0 puts the source on the patient's left
/// (+x), 90 anterior (-y). Row 0 of the image is the detector's top row (towards `vup`).
#[pyclass(name = "ConeBeam", module = "drr", frozen)]
pub struct PyConeBeam {
    inner: drr::ConeBeam,
    projection: Projection,
}

impl PyConeBeam {
    fn new_checked(inner: drr::ConeBeam) -> PyResult<PyConeBeam> {
        inner.validate().map_err(geometry_error)?;
        Ok(PyConeBeam {
            projection: inner.projection(),
            inner,
        })
    }
}

#[pymethods]
impl PyConeBeam {
    #[new]
    #[pyo3(signature = (gantry_angle_deg=0.0, sad_mm=1000.0, sid_mm=1500.0, dim=(512, 512), detector_size_mm=(600.0, 600.0), image_center=None, isocenter_mm=None, nrm=None, vup=None, parallel=false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        gantry_angle_deg: f64,
        sad_mm: f64,
        sid_mm: f64,
        dim: (usize, usize),
        detector_size_mm: (f64, f64),
        image_center: Option<(f64, f64)>,
        isocenter_mm: Option<&Bound<'_, PyAny>>,
        nrm: Option<&Bound<'_, PyAny>>,
        vup: Option<&Bound<'_, PyAny>>,
        parallel: bool,
    ) -> PyResult<PyConeBeam> {
        let d = drr::ConeBeam::default();
        PyConeBeam::new_checked(drr::ConeBeam {
            sad_mm,
            sid_mm,
            dim: dim_of(dim)?,
            detector_size_mm: [detector_size_mm.0, detector_size_mm.1],
            image_center_px: image_center.map(|c| [c.0, c.1]),
            isocenter_mm: match isocenter_mm {
                Some(v) => floats::<3>(v, "isocenter_mm")?,
                None => d.isocenter_mm,
            },
            gantry_angle_deg,
            nrm: nrm.map(|v| floats::<3>(v, "nrm")).transpose()?,
            vup: match vup {
                Some(v) => floats::<3>(v, "vup")?,
                None => d.vup,
            },
            parallel,
        })
    }

    /// `num_angles` views at gantry angles gantry_angle_deg + i * spacing_deg (default spacing
    /// 360 / num_angles), as `drr render --num-angles`. A view with `nrm` set is one view.
    #[pyo3(signature = (num_angles, spacing_deg=None))]
    fn sweep(&self, num_angles: usize, spacing_deg: Option<f64>) -> PyResult<Vec<PyConeBeam>> {
        if num_angles == 0 {
            return Err(value_error("num_angles: must be at least 1"));
        }
        if spacing_deg.is_some_and(|s| !s.is_finite()) {
            return Err(value_error("spacing_deg: must be finite"));
        }
        self.inner
            .sweep(num_angles, spacing_deg)
            .into_iter()
            .map(PyConeBeam::new_checked)
            .collect()
    }

    #[getter]
    fn dim(&self) -> (usize, usize) {
        (self.inner.dim[0], self.inner.dim[1])
    }
    #[getter]
    fn gantry_angle_deg(&self) -> f64 {
        self.inner.gantry_angle_deg
    }
    #[getter]
    fn sad_mm(&self) -> f64 {
        self.inner.sad_mm
    }
    #[getter]
    fn sid_mm(&self) -> f64 {
        self.inner.sid_mm
    }
    #[getter]
    fn detector_size_mm(&self) -> (f64, f64) {
        (
            self.inner.detector_size_mm[0],
            self.inner.detector_size_mm[1],
        )
    }
    #[getter]
    fn isocenter_mm(&self) -> (f64, f64, f64) {
        let v = self.inner.isocenter_mm;
        (v[0], v[1], v[2])
    }
    #[getter]
    fn parallel(&self) -> bool {
        self.inner.parallel
    }

    /// The 3x4 matrix P with (c w, r w, w) = P (x, y, z, 1): the pixel column c and row r of a
    /// world (LPS, mm) point. None for a parallel beam.
    #[getter]
    fn matrix<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        matrix_of(py, &self.projection)
    }

    /// Source, detector origin and pixel steps in world mm (the CLI's --geometry-sidecar JSON).
    #[getter]
    fn geometry(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        geometry_of(py, &self.projection)
    }

    fn __repr__(&self) -> String {
        let c = &self.inner;
        format!(
            "drr.ConeBeam(gantry_angle_deg={}, sad_mm={}, sid_mm={}, dim=({}, {}), detector_size_mm=({}, {}){})",
            c.gantry_angle_deg,
            c.sad_mm,
            c.sid_mm,
            c.dim[0],
            c.dim[1],
            c.detector_size_mm[0],
            c.detector_size_mm[1],
            if c.parallel { ", parallel=True" } else { "" }
        )
    }
}

/// A pinhole camera x ~ K (R X + t) (OpenCV's convention: pixel (u, v) = (col, row), pixel
/// centres at integers, row 0 at the top; X in world LPS mm). The rays run from the camera
/// centre to a detector `sid_mm` in front of it: put it beyond the volume.
#[pyclass(name = "Camera", module = "drr", frozen)]
pub struct PyCamera {
    projection: Projection,
    dim: [usize; 2],
}

#[pymethods]
impl PyCamera {
    #[new]
    #[pyo3(signature = (k, r, t, dim, sid_mm=1500.0))]
    fn new(
        k: &Bound<'_, PyAny>,
        r: &Bound<'_, PyAny>,
        t: &Bound<'_, PyAny>,
        dim: (usize, usize),
        sid_mm: f64,
    ) -> PyResult<PyCamera> {
        let dim = dim_of(dim)?;
        let projection = Projection::from_camera(
            matrix3(k, "K")?,
            matrix3(r, "R")?,
            floats::<3>(t, "t")?,
            dim[0],
            dim[1],
            sid_mm,
        )
        .map_err(geometry_error)?;
        Ok(PyCamera { projection, dim })
    }

    #[getter]
    fn dim(&self) -> (usize, usize) {
        (self.dim[0], self.dim[1])
    }

    /// The 3x4 matrix P, proportional to K [R | t], scaled so that points in front have w > 0.
    #[getter]
    fn matrix<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        matrix_of(py, &self.projection)
    }

    #[getter]
    fn geometry(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        geometry_of(py, &self.projection)
    }

    fn __repr__(&self) -> String {
        format!("drr.Camera(dim=({}, {}))", self.dim[0], self.dim[1])
    }
}

/// A 3x4 projection matrix P: (c w, r w, w) = P (x, y, z, 1) maps a world (LPS, mm) point to
/// pixel column c and row r. The rays run from the camera centre to a detector `sid_mm` in
/// front of it along the principal axis.
#[pyclass(name = "Matrix", module = "drr", frozen)]
pub struct PyMatrix {
    projection: Projection,
    dim: [usize; 2],
}

#[pymethods]
impl PyMatrix {
    #[new]
    #[pyo3(signature = (p, dim, sid_mm=1500.0))]
    fn new(p: &Bound<'_, PyAny>, dim: (usize, usize), sid_mm: f64) -> PyResult<PyMatrix> {
        let dim = dim_of(dim)?;
        let bad = || value_error("P: expected a 3x4 matrix (3 rows of 4 numbers)");
        let rows: Vec<Bound<'_, PyAny>> =
            p.try_iter().map_err(|_| bad())?.collect::<PyResult<_>>()?;
        if rows.len() != 3 {
            return Err(bad());
        }
        let mut m = [[0.0; 4]; 3];
        for (k, row) in rows.iter().enumerate() {
            m[k] = floats::<4>(row, "P").map_err(|_| bad())?;
        }
        let projection =
            Projection::from_matrix(m, dim[0], dim[1], sid_mm).map_err(geometry_error)?;
        Ok(PyMatrix { projection, dim })
    }

    #[getter]
    fn dim(&self) -> (usize, usize) {
        (self.dim[0], self.dim[1])
    }

    /// P, scaled so that points in front of the camera have w > 0.
    #[getter]
    fn matrix<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        matrix_of(py, &self.projection)
    }

    #[getter]
    fn geometry(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        geometry_of(py, &self.projection)
    }

    fn __repr__(&self) -> String {
        format!("drr.Matrix(dim=({}, {}))", self.dim[0], self.dim[1])
    }
}
