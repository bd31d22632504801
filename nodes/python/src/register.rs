//! `drr.register`: 2D/3D registration (`drr::register`) from Python. Targets are NumPy images
//! or image files, each with the view it was taken from; the renderers' calls run with the
//! GIL released, every candidate batch one `render_batch` on the devices.

use std::path::PathBuf;

use drr::register::image2d::{self, Intensity};
use drr::register::{
    CmaesOptions, MaskError, Metric, NelderMeadOptions, Optimizer, ParamScale, PoseRenderer,
    PyramidError, RegisterError, Registration, RegistrationResult, Stage, Target, assign_levels,
    mask_weights,
};
use drr::{Image, ImageKind, Projection};
use numpy::{PyArray2, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use crate::errors::{RenderError, read_error, to_py, value_error};
use crate::renderer::{PyRenderer, pose_of};
use crate::views::projection_of;

/// `obj` as a list: one item when it is a 2D array, a path or a view, else its items.
fn items<'py>(
    obj: &Bound<'py, PyAny>,
    one: impl Fn(&Bound<'py, PyAny>) -> bool,
) -> Vec<Bound<'py, PyAny>> {
    if one(obj) {
        return vec![obj.clone()];
    }
    match obj.try_iter() {
        Ok(it) => it.filter_map(Result::ok).collect(),
        Err(_) => vec![obj.clone()],
    }
}

fn ndim(obj: &Bound<'_, PyAny>) -> Option<usize> {
    obj.getattr("ndim").ok()?.extract().ok()
}

fn is_path(py: Python<'_>, obj: &Bound<'_, PyAny>) -> bool {
    obj.is_instance_of::<PyString>()
        || py
            .import("os")
            .and_then(|os| os.getattr("PathLike"))
            .and_then(|p| obj.is_instance(&p))
            .unwrap_or(false)
}

/// A 2D float32 array of `obj` (any dtype NumPy converts; bools become 0 and 1).
fn array2(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    what: &str,
) -> PyResult<(usize, usize, Vec<f32>)> {
    let np = py.import("numpy")?;
    let kw = PyDict::new(py);
    kw.set_item("dtype", "float32")?;
    let a = np
        .call_method("ascontiguousarray", (obj,), Some(&kw))
        .map_err(|e| value_error(format!("{what}: not an array of numbers ({e})")))?;
    let a = a.cast::<PyArray2<f32>>().map_err(|_| {
        value_error(format!(
            "{what}: expected a 2D (rows, cols) array, got {} dimensions",
            ndim(&a).unwrap_or(0)
        ))
    })?;
    let [rows, cols] = [a.shape()[0], a.shape()[1]];
    let ro = a.readonly();
    let data = ro
        .as_slice()
        .map_err(|e| value_error(format!("{what}: {e}")))?;
    Ok((rows, cols, data.to_vec()))
}

fn intensity_of(s: &str) -> PyResult<Intensity> {
    match s.to_ascii_lowercase().replace('_', "-").as_str() {
        "auto" => Ok(Intensity::Auto),
        "as-stored" => Ok(Intensity::AsStored),
        "inverted" => Ok(Intensity::Inverted),
        "linear-transmission" => Ok(Intensity::LinearTransmission),
        _ => Err(value_error(format!(
            "intensity: \"{s}\" is none of \"auto\", \"as-stored\", \"inverted\", \"linear-transmission\""
        ))),
    }
}

fn metric_of(s: &str) -> PyResult<Metric> {
    match s.to_ascii_lowercase().replace(['_', '-'], "").as_str() {
        "ncc" => Ok(Metric::Ncc),
        "gradncc" => Ok(Metric::GradNcc),
        "mncc" => Ok(Metric::MNCC),
        "mi" => Ok(Metric::MI),
        "nmi" => Ok(Metric::Mi {
            bins: 32,
            normalized: true,
        }),
        _ => Err(value_error(format!(
            "metric: \"{s}\" is none of \"ncc\", \"gradncc\", \"mncc\", \"mi\", \"nmi\""
        ))),
    }
}

fn image_of(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    k: usize,
    intensity: Intensity,
) -> PyResult<Image> {
    if is_path(py, obj) {
        let path: PathBuf = obj.extract()?;
        let read = py.detach(|| image2d::read(&path, intensity));
        return read.map(|i| i.image).map_err(read_error);
    }
    let (rows, cols, data) = array2(py, obj, &format!("targets[{k}]"))?;
    Ok(Image {
        rows,
        cols,
        kind: ImageKind::Other,
        window: None,
        data,
    })
}

/// A stage from a dict: `optimizer` ("cmaes" or "nelder-mead"), `detector_factor`, `level`,
/// and the optimizer's own options (CmaesOptions' or NelderMeadOptions' fields).
/// Also whether the dict named a `level`.
fn stage_of(py: Python<'_>, obj: &Bound<'_, PyAny>, s: usize) -> PyResult<(Stage, bool)> {
    let field = |f: &str| format!("stages[{s}].{f}");
    let d = obj
        .cast::<PyDict>()
        .map_err(|_| value_error(format!("stages[{s}]: expected a dict")))?;
    let mut options = serde_json::Map::new();
    let (mut optimizer, mut factor, mut level) = (None, 1usize, None);
    for (k, v) in d.iter() {
        let key: String = k
            .extract()
            .map_err(|_| value_error(format!("stages[{s}]: keys must be str")))?;
        let bad = |_| {
            value_error(format!(
                "{}: {v} is not a number of the right kind",
                field(&key)
            ))
        };
        match key.as_str() {
            "optimizer" => optimizer = Some(v.extract::<String>().map_err(bad)?),
            "detector_factor" => factor = v.extract().map_err(bad)?,
            "level" => level = Some(v.extract().map_err(bad)?),
            _ => {
                let json = py.import("json")?.call_method1("dumps", (&v,))?;
                let value = serde_json::from_str(&json.extract::<String>()?)
                    .map_err(|e| value_error(format!("{}: {e}", field(&key))))?;
                options.insert(key, value);
            }
        }
    }
    let options = serde_json::Value::Object(options);
    let bad = |e: serde_json::Error| value_error(format!("stages[{s}]: {e}"));
    let optimizer = match optimizer.as_deref().map(str::to_ascii_lowercase).as_deref() {
        Some("cmaes" | "cma-es") => {
            Optimizer::Cmaes(serde_json::from_value::<CmaesOptions>(options).map_err(bad)?)
        }
        Some("nelder-mead" | "nelder_mead" | "simplex") => Optimizer::NelderMead(
            serde_json::from_value::<NelderMeadOptions>(options).map_err(bad)?,
        ),
        Some(o) => {
            return Err(value_error(format!(
                "{}: \"{o}\" is none of \"cmaes\", \"nelder-mead\"",
                field("optimizer")
            )));
        }
        None => return Err(value_error(format!("{}: missing", field("optimizer")))),
    };
    let stage = Stage::new(optimizer)
        .detector_factor(factor)
        .level(level.unwrap_or(0));
    Ok((stage, level.is_some()))
}

/// `pyramid=`: a sequence of ints or the CLI's "F,F" text, one volume factor per stage.
fn pyramid_of(obj: &Bound<'_, PyAny>) -> PyResult<Vec<u32>> {
    let bad = || {
        value_error(format!(
            "pyramid: {obj} is not a sequence of whole numbers (e.g. [4, 2]) nor \"4,2\""
        ))
    };
    let factors: Vec<u32> = if let Ok(s) = obj.cast::<PyString>() {
        s.to_cow()?
            .split(',')
            .map(str::trim)
            .filter(|p| !p.is_empty())
            .map(|p| p.parse::<u32>().map_err(|_| bad()))
            .collect::<PyResult<_>>()?
    } else {
        obj.try_iter()
            .map_err(|_| bad())?
            .map(|f| f.and_then(|f| f.extract::<u32>()).map_err(|_| bad()))
            .collect::<PyResult<_>>()?
    };
    if factors.is_empty() {
        return Err(value_error("pyramid: names no factor; give one per stage"));
    }
    Ok(factors)
}

/// The library names the parts of `targets[k]`; Python passes them as separate arguments.
fn python_names(message: String, targets: usize) -> String {
    let mut m = message;
    for k in 0..targets {
        m = m
            .replace(&format!("targets[{k}].projection"), &format!("views[{k}]"))
            .replace(&format!("targets[{k}].mask"), &format!("masks[{k}]"))
            .replace(&format!("targets[{k}].image"), &format!("targets[{k}]"));
    }
    m
}

fn register_error(py: Python<'_>, e: RegisterError, targets: usize) -> PyErr {
    match e {
        RegisterError::Render(d) => to_py(py, d),
        RegisterError::Renderer { .. } => RenderError::new_err(e.to_string()),
        e => value_error(python_names(e.to_string(), targets)),
    }
}

/// How a registration ended: the pose found and how the search went.
#[pyclass(name = "RegistrationResult", module = "drr", frozen)]
pub struct PyRegistrationResult {
    result: RegistrationResult,
}

#[pymethods]
impl PyRegistrationResult {
    /// (rx, ry, rz, tx, ty, tz): degrees about the volume's centre (x first), then mm, as
    /// `Renderer.render(view, pose=...)` takes it.
    #[getter]
    fn pose(&self) -> (f64, f64, f64, f64, f64, f64) {
        let p = self.result.pose_array();
        (p[0], p[1], p[2], p[3], p[4], p[5])
    }
    /// The similarity at `pose` (mean over the targets; higher is more similar).
    #[getter]
    fn metric(&self) -> f64 {
        self.result.metric
    }
    /// The similarity at the initial pose, at the first stage's detector size.
    #[getter]
    fn initial_metric(&self) -> f64 {
        self.result.initial_metric
    }
    /// The best similarity after each iteration of every stage.
    #[getter]
    fn history(&self) -> Vec<f64> {
        self.result.history.clone()
    }
    /// Poses evaluated (each renders one image per target).
    #[getter]
    fn evaluations(&self) -> usize {
        self.result.evaluations
    }
    /// Images rendered (poses x targets).
    #[getter]
    fn renders(&self) -> usize {
        self.result.renders
    }
    #[getter]
    fn seconds(&self) -> f64 {
        self.result.seconds
    }
    /// Whether the last stage (the one that decides the pose) converged.
    #[getter]
    fn converged(&self) -> bool {
        self.result.converged
    }
    /// Why the last stage stopped, in words.
    #[getter]
    fn stop(&self) -> String {
        self.result.stop.to_string()
    }
    /// What each stage did: a list of dicts (optimizer, detector_factor, level, evaluations,
    /// iterations, seconds, metric, converged, stop).
    #[getter]
    fn stages(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let json = self.result.to_json()["stages"].to_string();
        Ok(py.import("json")?.call_method1("loads", (json,))?.unbind())
    }
    /// The result as JSON text ("format": "drr registration 1").
    fn to_json(&self) -> String {
        self.result.to_json().to_string()
    }
    fn __repr__(&self) -> String {
        let p = self.result.pose_array();
        format!(
            "drr.RegistrationResult(pose=({:.3}, {:.3}, {:.3}, {:.3}, {:.3}, {:.3}), metric={:.5}, converged={}, evaluations={})",
            p[0],
            p[1],
            p[2],
            p[3],
            p[4],
            p[5],
            self.result.metric,
            if self.result.converged {
                "True"
            } else {
                "False"
            },
            self.result.evaluations
        )
    }
}

/// 2D/3D registration: the volume pose whose DRRs best match `targets`, each seen from its
/// view (several views, e.g. AP and lateral, are registered jointly: the loss is the mean of
/// their similarities).
///
/// - `renderer`: a Renderer, or a sequence of them (the volume pyramid: a stage's `level`
///   picks one).
/// - `targets`: a 2D array (rows, cols) or an image file (PNG, TIFF, PFM, NPY, DICOM), or a
///   sequence of them (a (N, rows, cols) array is N targets); bright where attenuation is high,
///   as a DRR's line integral (files are converted as `intensity` says).
/// - `views`: a view per target (or one view for one target), each of the target's size.
/// - `masks`: None, or per target None or a (rows, cols) array of the target's shape (bool,
///   uint8, float: as `drr register --target-mask`, each pixel weighs value / max, so pixels of
///   0 or False are ignored: collimator edges, burnt-in text).
/// - `mask_border`: pixels ignored along each edge of every target (`--mask-border`; default
///   0), combined with `masks`.
/// - `metric`: "gradncc" (default), "ncc", "mncc" (DiffPose's multiscale NCC), "mi", "nmi".
/// - `initial_pose`: (rx, ry, rz, tx, ty, tz) to start from, degrees and mm.
/// - `stages`: None (CMA-ES on a half-size detector, then Nelder-Mead at full size), or a list
///   of dicts: `optimizer` ("cmaes" or "nelder-mead"), `detector_factor`, `level`, and the
///   optimizer's options (cmaes: population, sigma, max_evaluations, tol_x, tol_f, seed;
///   nelder-mead: step, max_evaluations, tol_x, tol_f), in units of 1 degree = the arc of
///   `radius_mm` (the body's radius about the volume centre, default 100 mm).
/// - `pyramid`: None (every stage marches the full volume), or one volume factor per stage
///   (`[2, 1]` or `"2,1"`, as `drr register --pyramid`; 1 to 16): a stage with factor F
///   marches the volume averaged F x F x F voxels into one (renderers for the distinct factors
///   are made from `renderer`, on its devices, for this call). With a pyramid, pass one
///   renderer and no stage `level`.
#[pyfunction]
#[pyo3(signature = (renderer, targets, views, *, masks=None, mask_border=0, metric="gradncc", initial_pose=None, stages=None, pyramid=None, radius_mm=100.0, intensity="auto"))]
#[allow(clippy::too_many_arguments)]
pub fn register(
    py: Python<'_>,
    renderer: &Bound<'_, PyAny>,
    targets: &Bound<'_, PyAny>,
    views: &Bound<'_, PyAny>,
    masks: Option<&Bound<'_, PyAny>>,
    mask_border: usize,
    metric: &str,
    initial_pose: Option<&Bound<'_, PyAny>>,
    stages: Option<&Bound<'_, PyAny>>,
    pyramid: Option<&Bound<'_, PyAny>>,
    radius_mm: f64,
    intensity: &str,
) -> PyResult<PyRegistrationResult> {
    let renderers: Vec<Bound<'_, PyRenderer>> = items(renderer, |o| o.cast::<PyRenderer>().is_ok())
        .iter()
        .map(|r| {
            r.cast::<PyRenderer>()
                .cloned()
                .map_err(|_| value_error("renderer: expected a drr.Renderer or a sequence of them"))
        })
        .collect::<PyResult<_>>()?;
    if renderers.is_empty() {
        return Err(value_error("renderer: none given"));
    }
    for (i, a) in renderers.iter().enumerate() {
        if renderers[..i].iter().any(|b| b.is(a)) {
            return Err(value_error(format!(
                "renderer[{i}]: the same renderer twice; stages may share one level instead"
            )));
        }
    }
    let intensity = intensity_of(intensity)?;
    let metric = metric_of(metric)?;
    if !(radius_mm.is_finite() && radius_mm > 0.0) {
        return Err(value_error(format!(
            "radius_mm: {radius_mm} must be positive and finite"
        )));
    }
    let one_image = |o: &Bound<'_, PyAny>| is_path(py, o) || ndim(o) == Some(2);
    let images: Vec<Image> = items(targets, one_image)
        .iter()
        .enumerate()
        .map(|(k, t)| image_of(py, t, k, intensity))
        .collect::<PyResult<_>>()?;
    let projections: Vec<Projection> = match projection_of(views) {
        Ok(p) => vec![p],
        Err(_) => items(views, |_| false)
            .iter()
            .map(projection_of)
            .collect::<PyResult<_>>()?,
    };
    if projections.len() != images.len() {
        return Err(value_error(format!(
            "{} targets and {} views: give a view per target",
            images.len(),
            projections.len()
        )));
    }
    let mut list: Vec<Target> = images
        .into_iter()
        .zip(projections)
        .map(|(i, p)| Target::new(i, p))
        .collect();
    let mut given: Vec<Option<(usize, usize, Vec<f32>)>> = vec![None; list.len()];
    if let Some(m) = masks.filter(|m| !m.is_none()) {
        let ms = items(m, |o| ndim(o) == Some(2));
        if ms.len() != list.len() {
            return Err(value_error(format!(
                "masks: {} for {} targets: give one per target (None for none)",
                ms.len(),
                list.len()
            )));
        }
        for (k, m) in ms.iter().enumerate() {
            if !m.is_none() {
                given[k] = Some(array2(py, m, &format!("masks[{k}]"))?);
            }
        }
    }
    for (k, (t, m)) in list.iter_mut().zip(&given).enumerate() {
        let shape = [t.image.rows, t.image.cols];
        let mask = m.as_ref().map(|(r, c, v)| (&v[..], *r, *c));
        t.mask =
            mask_weights(mask, shape, &format!("targets[{k}]"), mask_border).map_err(
                |e| match e {
                    MaskError::Border { .. } => {
                        value_error(format!("mask_border: {mask_border} {e}"))
                    }
                    e => value_error(format!("masks[{k}]: {e}")),
                },
            )?;
    }
    for (k, t) in list.iter().enumerate() {
        for (i, r) in renderers.iter().enumerate() {
            let [rows, cols] = r.get().max_detector_px();
            if t.projection.rows > rows || t.projection.cols > cols {
                return Err(value_error(format!(
                    "views[{k}] is {}x{}, larger than renderer[{i}]'s max_detector ({rows}, {cols})",
                    t.projection.rows, t.projection.cols
                )));
            }
        }
    }
    let count = list.len();
    let mut registration = Registration::new(list, metric)
        .map_err(|e| register_error(py, e, count))?
        .initial_pose(pose_of(initial_pose).map_err(|e| {
            value_error(e.value(py).to_string().replacen("pose", "initial_pose", 1))
        })?)
        .scale(ParamScale::for_radius(radius_mm));
    let (mut schedule, levels_given) = match stages.filter(|s| !s.is_none()) {
        Some(s) => {
            let list: Vec<(Stage, bool)> = items(s, |o| o.cast::<PyDict>().is_ok())
                .iter()
                .enumerate()
                .map(|(k, d)| stage_of(py, d, k))
                .collect::<PyResult<_>>()?;
            let given = list.iter().any(|(_, l)| *l);
            (list.into_iter().map(|(s, _)| s).collect(), given)
        }
        None => (Stage::default_schedule(), false),
    };
    // The volume pyramid: a renderer per distinct factor, made as `renderer` was.
    let mut levels: Vec<PyRenderer> = Vec::new();
    if let Some(p) = pyramid.filter(|p| !p.is_none()) {
        if renderers.len() > 1 || levels_given {
            return Err(value_error(
                "pyramid: makes the levels from one renderer; pass one renderer and no stage \
                 `level`, or several renderers and each stage's `level` instead",
            ));
        }
        let factors = pyramid_of(p)?;
        let distinct = assign_levels(&factors, &mut schedule).map_err(|e| match e {
            PyramidError::Count { .. } if stages.is_none_or(|s| s.is_none()) => value_error(
                format!("pyramid: {e} (the default schedule has 2: CMA-ES, then Nelder-Mead)"),
            ),
            e => value_error(format!("pyramid: {e}")),
        })?;
        for f in distinct {
            levels.push(renderers[0].get().downsampled(py, f)?);
        }
    }
    registration = registration.stages(schedule);
    let inners: Vec<&PyRenderer> = if levels.is_empty() {
        renderers.iter().map(|r| r.get()).collect()
    } else {
        levels.iter().collect()
    };
    let result = crate::renderer::with_renderers(py, &inners, |rs| {
        let mut dyns: Vec<&mut dyn PoseRenderer> = rs
            .iter_mut()
            .map(|r| &mut **r as &mut dyn PoseRenderer)
            .collect();
        registration.run(&mut dyns)
    })?;
    result
        .map(|result| PyRegistrationResult { result })
        .map_err(|e| register_error(py, e, count))
}
