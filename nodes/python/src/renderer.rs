//! `drr.Renderer`: a graph planned on devices with a volume uploaded (`drr::Renderer`), called
//! per view. The GIL is released while the devices work. Several Python threads may share one
//! renderer: a mutex around the Rust renderer takes their calls one at a time (waiting for it
//! with the GIL released), as one renderer's bricks march one frame set at a time anyway.

use std::ffi::CString;
use std::path::PathBuf;
use std::sync::Arc;

use drr::engine::backend::opencl::OpenClBackend;
use drr::engine::backend::sim::SimBackend;
use drr::engine::{Backend, Executor, Frame, Trace};
use drr::geometry::Pose;
use drr::register::{PoseRenderer, PoseView};
use drr::scene::{HuConversion, RenderOptions};
use drr::vocab::{Drr, View};
use drr::{DrrError, DrrGraph, Projection, Setup};
use numpy::ndarray::{Array2, Array3};
use numpy::{PyArray2, PyArray3};
use parking_lot::Mutex;
use pyo3::exceptions::PyRuntimeWarning;
use pyo3::prelude::*;
use pyo3::types::PyString;

use crate::devices::{self, Choice};
use crate::errors::{RenderError, to_py, value_error};
use crate::views::projection_of;
use crate::volume::{PyVolume, floats};

/// The Rust renderer on whichever backend it was opened.
pub(crate) enum AnyRenderer {
    OpenCl(drr::Renderer<OpenClBackend>),
    Reference(drr::Renderer<SimBackend>),
}

/// `on!(any, r => expr)`: `expr` with `r` the renderer, whatever its backend.
macro_rules! on {
    ($any:expr, $r:ident => $e:expr) => {
        match $any {
            AnyRenderer::OpenCl($r) => $e,
            AnyRenderer::Reference($r) => $e,
        }
    };
}

impl PoseRenderer for AnyRenderer {
    fn render_batch(&mut self, views: &[PoseView]) -> Result<Vec<drr::Image>, DrrError> {
        on!(self, r => PoseRenderer::render_batch(r, views))
    }
}

struct Inner {
    r: AnyRenderer,
    /// The frames of the last render call, for `trace()` and `profile()`.
    last: Vec<Frame<Drr>>,
    /// Seconds the last `render` spent in the Rust API (for the overhead benchmark).
    last_rust_s: f64,
}

/// Why a call inside the released GIL failed.
enum CallError {
    Closed,
    Drr(DrrError),
}

impl From<DrrError> for CallError {
    fn from(e: DrrError) -> Self {
        CallError::Drr(e)
    }
}

fn call_err(py: Python<'_>, e: CallError) -> PyErr {
    match e {
        CallError::Closed => RenderError::new_err("the renderer is closed"),
        CallError::Drr(e) => to_py(py, e),
    }
}

/// A pose (rx, ry, rz, tx, ty, tz): rotations about the world x, y, z axes in degrees (x
/// first) about the volume's centre, then a translation in mm, as `drr render --pose`.
pub(crate) fn pose_of(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Pose> {
    let Some(o) = obj.filter(|o| !o.is_none()) else {
        return Ok(Pose::default());
    };
    let v = floats::<6>(o, "pose (rx, ry, rz, tx, ty, tz)")?;
    if v.iter().any(|x| !x.is_finite()) {
        return Err(value_error(format!("pose: {v:?} must be finite")));
    }
    Ok(Pose {
        rotation_deg: [v[0], v[1], v[2]],
        translation_mm: [v[3], v[4], v[5]],
        centre_mm: None,
    })
}

fn model_of(s: &str) -> PyResult<drr::brick::Model> {
    use drr::brick::Model;
    match s.to_ascii_lowercase().as_str() {
        "exact" => Ok(Model::Exact),
        "trilinear" => Ok(Model::Trilinear),
        "nearest" => Ok(Model::Nearest),
        _ => Err(value_error(format!(
            "algorithm: \"{s}\" is none of \"exact\", \"trilinear\", \"nearest\""
        ))),
    }
}

/// The graph `graph=` names: None (the built-in pipeline), RON text (a str holding "("), or a
/// path (str or os.PathLike), kept so that a pyramid level can parse it again (a graph is not
/// Clone).
#[derive(Clone)]
enum GraphSource {
    Default,
    Text(String),
    Path(PathBuf),
}

impl GraphSource {
    fn of(graph: Option<&Bound<'_, PyAny>>) -> PyResult<GraphSource> {
        Ok(match graph.filter(|g| !g.is_none()) {
            None => GraphSource::Default,
            Some(g) => match g.cast::<PyString>().map(|s| s.to_cow()) {
                Ok(Ok(text)) if text.contains('(') => GraphSource::Text(text.into_owned()),
                _ => {
                    let p = g.extract::<PathBuf>()?;
                    GraphSource::Path(std::path::absolute(&p).unwrap_or(p))
                }
            },
        })
    }

    fn parse(&self, py: Python<'_>) -> PyResult<DrrGraph> {
        match self {
            GraphSource::Default => drr::parse_graph("graphs/default.ron", drr::DEFAULT_GRAPH),
            GraphSource::Text(text) => drr::parse_graph("<graph text>", text),
            GraphSource::Path(p) => drr::load_graph(p),
        }
        .map_err(|e| to_py(py, e))
    }
}

/// How a renderer was made: its volume pyramid's levels (`drr.register(pyramid=)`) are made
/// the same way, on the same devices.
#[derive(Clone)]
struct Recipe {
    graph: GraphSource,
    options: RenderOptions,
    choice: Choice,
    max_detector: [usize; 2],
    max_batch: usize,
}

fn warn_all(py: Python<'_>, lines: &[String]) -> PyResult<()> {
    let category = py.get_type::<PyRuntimeWarning>();
    for l in lines {
        let msg = CString::new(l.replace('\0', " ")).expect("NULs replaced");
        PyErr::warn(py, category.as_any(), &msg, 2)?;
    }
    Ok(())
}

fn open<B: Backend>(
    exec: &Executor<B>,
    graph: Arc<DrrGraph>,
    volume: Arc<drr::Volume>,
    max_detector: [usize; 2],
    max_batch: usize,
    devices: Option<&[drr::engine::DeviceInfo]>,
) -> Result<drr::Renderer<B>, DrrError> {
    let setup = Setup {
        max_detector,
        max_batch,
        devices,
        ..Setup::default()
    };
    drr::Renderer::with(exec, graph, volume, setup)
}

/// The batch's views (one view broadcast over the poses, or one pose over the views).
fn batch_of(
    views: &Bound<'_, PyAny>,
    poses: Option<&Bound<'_, PyAny>>,
) -> PyResult<(Vec<Projection>, Vec<Pose>)> {
    let projections: Vec<Projection> = match projection_of(views) {
        Ok(p) => vec![p],
        Err(_) => views
            .try_iter()
            .map_err(|_| value_error("views: expected a view or a sequence of views"))?
            .map(|v| projection_of(&v?))
            .collect::<PyResult<_>>()?,
    };
    let poses: Vec<Pose> = match poses.filter(|p| !p.is_none()) {
        None => vec![Pose::default()],
        Some(p) => p
            .try_iter()
            .map_err(|_| value_error("poses: expected a sequence of (rx, ry, rz, tx, ty, tz)"))?
            .map(|x| pose_of(Some(&x?)))
            .collect::<PyResult<_>>()?,
    };
    let n = projections.len().max(poses.len());
    for (what, len) in [("views", projections.len()), ("poses", poses.len())] {
        if len == 0 {
            return Err(value_error(format!("{what}: empty")));
        }
        if len != 1 && len != n {
            return Err(value_error(format!(
                "{} views and {} poses: give as many of each, or one of either",
                projections.len(),
                poses.len()
            )));
        }
    }
    let at = |k: usize, len: usize| if len == 1 { 0 } else { k };
    Ok((
        (0..n)
            .map(|k| projections[at(k, projections.len())])
            .collect(),
        (0..n).map(|k| poses[at(k, poses.len())]).collect(),
    ))
}

/// Renders DRRs of one volume through a pipeline graph on OpenCL devices (or drr's CPU
/// reference kernels). Images are float32 (rows, cols), row 0 the detector's top row: line
/// integrals of attenuation (dimensionless), or transmitted fractions with `exponential=True`.
///
/// - `graph`: None (the built-in pipeline, graphs/default.ron), a path, or RON text (a str
///   containing "(").
/// - `devices`: "all" (as `drr render` without --devices: the graph's placement, else every
///   OpenCL device; with no OpenCL runtime, the CPU reference kernels, with a warning),
///   "reference" (the CPU reference kernels), a list as --devices takes it ("0,2",
///   "gpu,cpu"), or a sequence of indices and names.
/// - `algorithm` ("exact", "trilinear", "nearest"), `step` (voxels) and `exponential` edit the
///   graph as the CLI's flags do; a volume in 1/mm (units "mu") skips the HU conversion.
/// - `max_detector`: the largest (rows, cols) of the views it will render.
/// - `max_batch`: the most views one frame renders in `render_batch` (each brick marches them
///   in one launch: a registration population's poses share the volume's reads and the
///   frame's fixed costs); device memory for images and tiles grows with it. 1: a view a
///   frame, two frames in flight. A graph with whole-image filters renders a view a frame.
///
/// Several Python threads may call one renderer: the calls run one at a time. Use it as a
/// context manager (or call close()) to free the devices' memory at a known point.
#[pyclass(name = "Renderer", module = "drr", frozen)]
pub struct PyRenderer {
    inner: Mutex<Option<Inner>>,
    volume: Py<PyVolume>,
    max_detector: [usize; 2],
    backend: &'static str,
    recipe: Recipe,
}

impl PyRenderer {
    pub(crate) fn max_detector_px(&self) -> [usize; 2] {
        self.max_detector
    }

    /// A renderer made as this one was, its volume averaged `factor`³ voxels into one before
    /// the march (a volume pyramid level, `drr::register::downsampled`), on the same devices
    /// (the CPU reference kernels where this one fell back to them).
    pub(crate) fn downsampled(&self, py: Python<'_>, factor: u32) -> PyResult<PyRenderer> {
        let mut recipe = self.recipe.clone();
        if self.backend == "reference" {
            recipe.choice = Choice::Reference;
        }
        PyRenderer::build(py, self.volume.bind(py).clone(), recipe, factor)
    }

    fn build(
        py: Python<'_>,
        volume: Bound<'_, PyVolume>,
        recipe: Recipe,
        factor: u32,
    ) -> PyResult<PyRenderer> {
        let mut graph = recipe.graph.parse(py)?;
        let vol = volume.get().inner.clone();
        drr::scene::apply_options(&mut graph, &recipe.options).map_err(|e| to_py(py, e))?;
        let graph = Arc::new(drr::register::downsampled(graph, factor).map_err(|e| to_py(py, e))?);
        let (max_detector, max_batch) = (recipe.max_detector, recipe.max_batch);
        let mut notes = Vec::new();
        let opened = py.detach(|| -> Result<AnyRenderer, DrrError> {
            let on_reference = |graph| {
                let exec = devices::reference();
                open(&exec, graph, vol.clone(), max_detector, max_batch, None)
                    .map(AnyRenderer::Reference)
            };
            match &recipe.choice {
                Choice::Reference => on_reference(graph),
                Choice::Default => match devices::opencl() {
                    Ok(exec) => open(&exec, graph, vol.clone(), max_detector, max_batch, None)
                        .map(AnyRenderer::OpenCl),
                    // A mistyped DRR_FAULT is bad input, not a missing runtime.
                    Err(e) if e.is_bad_input() => Err(e),
                    Err(e) => {
                        notes.push(format!(
                            "drr: {e}; rendering with drr's CPU reference kernels instead (slow)"
                        ));
                        on_reference(graph)
                    }
                },
                Choice::Some(selectors) => {
                    let exec = devices::opencl()?;
                    let chosen = drr::render::select_devices(exec.devices(), selectors)?;
                    open(
                        &exec,
                        graph,
                        vol.clone(),
                        max_detector,
                        max_batch,
                        Some(&chosen),
                    )
                    .map(AnyRenderer::OpenCl)
                }
            }
        });
        let mut r = opened.map_err(|e| to_py(py, e))?;
        notes.extend(
            on!(&mut r, r => r.take_warnings())
                .iter()
                .map(|w| format!("drr: {w}")),
        );
        warn_all(py, &notes)?;
        let backend = match r {
            AnyRenderer::OpenCl(_) => "opencl",
            AnyRenderer::Reference(_) => "reference",
        };
        Ok(PyRenderer {
            inner: Mutex::new(Some(Inner {
                r,
                last: Vec::new(),
                last_rust_s: 0.0,
            })),
            volume: volume.unbind(),
            max_detector,
            backend,
            recipe,
        })
    }

    fn check_detector(&self, p: &Projection) -> PyResult<()> {
        let [rows, cols] = self.max_detector;
        if p.rows > rows || p.cols > cols {
            return Err(value_error(format!(
                "view dim ({}, {}) is larger than the renderer's max_detector ({rows}, {cols}): make the Renderer with max_detector=({}, {}) or more",
                p.rows, p.cols, p.rows, p.cols
            )));
        }
        Ok(())
    }

    /// Runs `f` on the Rust renderer with the GIL released; emits its warnings.
    fn with_renderer<T: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut Inner) -> Result<T, DrrError> + Send,
    ) -> PyResult<T> {
        let (result, warnings) = py.detach(|| {
            let mut guard = self.inner.lock();
            let Some(inner) = guard.as_mut() else {
                return (Err(CallError::Closed), Vec::new());
            };
            let result = f(inner).map_err(CallError::from);
            let warnings: Vec<String> = on!(&mut inner.r, r => r.take_warnings())
                .iter()
                .map(|w| format!("drr: {w}"))
                .collect();
            (result, warnings)
        });
        warn_all(py, &warnings)?;
        result.map_err(|e| call_err(py, e))
    }
}

/// Runs `f` on the Rust renderers of `renderers` (distinct) with the GIL released, each locked
/// (in address order, so that two calls naming the same renderers in another order cannot
/// deadlock); emits their warnings. Their last frames are dropped: `trace()` and `profile()`
/// describe render calls only.
pub(crate) fn with_renderers<T: Send>(
    py: Python<'_>,
    renderers: &[&PyRenderer],
    f: impl FnOnce(&mut [&mut AnyRenderer]) -> T + Send,
) -> PyResult<T> {
    let (result, warnings) = py.detach(|| {
        let mut order: Vec<usize> = (0..renderers.len()).collect();
        order.sort_by_key(|&k| std::ptr::from_ref(renderers[k]) as usize);
        let mut guards: Vec<_> = (0..renderers.len()).map(|_| None).collect();
        for k in order {
            guards[k] = Some(renderers[k].inner.lock());
        }
        let mut inners = Vec::with_capacity(guards.len());
        for g in guards.iter_mut() {
            match g.as_mut().and_then(|g| g.as_mut()) {
                Some(inner) => inners.push(inner),
                None => return (Err(CallError::Closed), Vec::new()),
            }
        }
        let mut rs: Vec<&mut AnyRenderer> = Vec::with_capacity(inners.len());
        let mut warnings = Vec::new();
        for inner in inners {
            inner.last.clear();
            rs.push(&mut inner.r);
        }
        let result = f(&mut rs);
        for r in rs {
            warnings.extend(
                on!(r, r => r.take_warnings())
                    .iter()
                    .map(|w| format!("drr: {w}")),
            );
        }
        (Ok(result), warnings)
    });
    warn_all(py, &warnings)?;
    result.map_err(|e| call_err(py, e))
}

fn view_of<B: Backend>(r: &drr::Renderer<B>, projection: Projection, pose: &Pose) -> View {
    View {
        projection,
        world_from_volume: pose.world_from_volume(r.volume().centre_mm()),
    }
}

#[pymethods]
impl PyRenderer {
    #[new]
    #[pyo3(signature = (volume, graph=None, devices=None, algorithm=None, step=None, exponential=false, max_detector=(512, 512), max_batch=1))]
    #[pyo3(
        text_signature = "(volume, graph=None, devices=\"all\", algorithm=None, step=None, exponential=False, max_detector=(512, 512), max_batch=1)"
    )]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        volume: Bound<'_, PyVolume>,
        graph: Option<&Bound<'_, PyAny>>,
        devices: Option<&Bound<'_, PyAny>>,
        algorithm: Option<&str>,
        step: Option<f32>,
        exponential: bool,
        max_detector: (usize, usize),
        max_batch: usize,
    ) -> PyResult<PyRenderer> {
        let max_detector = [max_detector.0, max_detector.1];
        if max_detector.contains(&0) {
            return Err(value_error(format!(
                "max_detector: {max_detector:?} has no pixels"
            )));
        }
        if max_batch == 0 {
            return Err(value_error("max_batch: 0 views a frame; give 1 or more"));
        }
        let choice = match devices.filter(|d| !d.is_none()) {
            None => Choice::Default,
            Some(d) => devices::choice(d)?,
        };
        let vol = volume.get().inner.clone();
        // The flags' edits, as `drr render --algorithm --step --exponential`; a volume in 1/mm
        // is not converted from HU (`--hu-conversion none`).
        let options = RenderOptions {
            model: algorithm.map(model_of).transpose()?,
            step_voxels: step,
            hu_conversion: (vol.units == drr::Units::MuPerMm).then_some(HuConversion::None),
            exponential,
        };
        let recipe = Recipe {
            graph: GraphSource::of(graph)?,
            options,
            choice,
            max_detector,
            max_batch,
        };
        PyRenderer::build(py, volume, recipe, 1)
    }

    /// One DRR: float32 (rows, cols), row 0 the detector's top row. `pose` = (rx, ry, rz, tx,
    /// ty, tz) moves the volume (degrees about the world axes through its centre, x first,
    /// then mm) without moving its bricks.
    #[pyo3(signature = (view, pose=None))]
    fn render<'py>(
        &self,
        py: Python<'py>,
        view: &Bound<'py, PyAny>,
        pose: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let projection = projection_of(view)?;
        self.check_detector(&projection)?;
        let pose = pose_of(pose)?;
        let image = self.with_renderer(py, |inner| {
            let (image, frame) = on!(&mut inner.r, r => {
                let v = view_of(r, projection, &pose);
                let t = std::time::Instant::now();
                let out = r.render_view_frame(&v);
                inner.last_rust_s = t.elapsed().as_secs_f64();
                out
            })?;
            inner.last.clear();
            inner.last.push(frame);
            Ok(image)
        })?;
        let (rows, cols) = (image.rows, image.cols);
        let a = Array2::from_shape_vec((rows, cols), image.data)
            .map_err(|e| RenderError::new_err(e.to_string()))?;
        // The image's own buffer becomes the array's: no copy.
        Ok(PyArray2::from_owned_array(py, a))
    }

    /// Several DRRs as one float32 (N, rows, cols) array: `views` (a sequence, or one view for
    /// every pose) with `poses` (a sequence of (rx, ry, rz, tx, ty, tz), or None). Frames of
    /// `max_batch` views, two in flight: the devices march the next frame while the host adds
    /// up the last one, whose pixels are copied once, from drr's output buffer into the array.
    /// Every view needs the same `dim`.
    #[pyo3(signature = (views, poses=None))]
    fn render_batch<'py>(
        &self,
        py: Python<'py>,
        views: &Bound<'py, PyAny>,
        poses: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let (projections, poses) = batch_of(views, poses)?;
        let (rows, cols) = (projections[0].rows, projections[0].cols);
        for (k, p) in projections.iter().enumerate() {
            self.check_detector(p)?;
            if (p.rows, p.cols) != (rows, cols) {
                return Err(value_error(format!(
                    "views: view {k} is {}x{}, view 0 is {rows}x{cols}: one batch has one detector size",
                    p.rows, p.cols
                )));
            }
        }
        let n = projections.len();
        let stack = self.with_renderer(py, |inner| {
            let mut stack = vec![0f32; n * rows * cols];
            let mut frames = Vec::with_capacity(n);
            on!(&mut inner.r, r => {
                let views: Vec<View> = projections
                    .iter()
                    .zip(&poses)
                    .map(|(p, pose)| view_of(r, *p, pose))
                    .collect();
                // Each pixel is copied once, from its frame's output into the stack.
                r.render_views_into(&views, &mut stack, |_, frame| {
                    frames.push(frame);
                    Ok(())
                })
            })?;
            inner.last = frames;
            Ok(stack)
        })?;
        let a = Array3::from_shape_vec((n, rows, cols), stack)
            .map_err(|e| RenderError::new_err(e.to_string()))?;
        Ok(PyArray3::from_owned_array(py, a))
    }

    /// Writes a Chrome/Perfetto trace (JSON, ui.perfetto.dev) of the setup and of the frames
    /// of the last render()/render_batch() call, as `drr render --trace` does. (The DRR_TRACE
    /// environment variable traces every frame a renderer renders instead.)
    fn trace(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        self.with_renderer(py, |inner| {
            let mut trace = on!(&inner.r, r => Trace::for_session(r.session()));
            for f in &inner.last {
                trace.push_frame(f);
            }
            let json = serde_json::to_vec(&trace.to_chrome_json()).map_err(DrrError::other)?;
            Ok(drr::output::write_atomic(&path, &json)?)
        })
    }

    /// Each node's share of every device's time in the frames of the last render call (the
    /// table `drr render --profile` prints).
    fn profile(&self, py: Python<'_>) -> PyResult<String> {
        self.with_renderer(py, |inner| {
            if inner.last.is_empty() {
                return Err(DrrError::usage(
                    "profile: nothing rendered yet (call render() or render_batch() first)",
                ));
            }
            let frames: Vec<_> = inner.last.iter().map(|f| f.into()).collect();
            Ok(on!(&inner.r, r => drr::engine::profile(r.plan(), &frames)).to_string())
        })
    }

    /// The plan: bricks, devices, queues (what `drr render --plan` prints).
    #[getter]
    fn plan(&self, py: Python<'_>) -> PyResult<String> {
        self.with_renderer(py, |inner| Ok(on!(&inner.r, r => r.plan().to_string())))
    }

    /// Labels of the devices the bricks are on ("cpu0", "gpu1"; "cpu0" is the CPU reference
    /// when `backend` is "reference").
    #[getter]
    fn devices(&self, py: Python<'_>) -> PyResult<Vec<String>> {
        self.with_renderer(py, |inner| {
            Ok(on!(&inner.r, r => r.plan().devices.iter().map(|d| d.label()).collect()))
        })
    }

    /// "opencl", or "reference" (drr's CPU reference kernels).
    #[getter]
    fn backend(&self) -> &'static str {
        self.backend
    }

    #[getter]
    fn volume(&self, py: Python<'_>) -> Py<PyVolume> {
        self.volume.clone_ref(py)
    }

    /// The largest (rows, cols) a view may have.
    #[getter]
    fn max_detector(&self) -> (usize, usize) {
        (self.max_detector[0], self.max_detector[1])
    }

    /// The most views one frame of `render_batch` renders (1 for a graph with whole-image
    /// filters, whatever `max_batch` asked).
    #[getter]
    fn max_batch(&self, py: Python<'_>) -> PyResult<usize> {
        self.with_renderer(py, |inner| Ok(on!(&inner.r, r => r.max_batch())))
    }

    /// Frees the devices' memory now; later calls raise drr.RenderError.
    fn close(&self, py: Python<'_>) {
        let gone = py.detach(|| self.inner.lock().take());
        py.detach(move || drop(gone));
    }

    fn __enter__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    #[pyo3(signature = (*_args))]
    fn __exit__(&self, py: Python<'_>, _args: &Bound<'_, pyo3::types::PyTuple>) -> bool {
        self.close(py);
        false
    }

    /// For the overhead benchmark: the seconds each of `n` calls of the Rust API
    /// (`Renderer::render_view_frame`, what render() calls) takes in a loop in Rust, on this
    /// renderer, with no Python in between.
    #[pyo3(signature = (view, n, pose=None))]
    fn _rust_loop(
        &self,
        py: Python<'_>,
        view: &Bound<'_, PyAny>,
        n: usize,
        pose: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Vec<f64>> {
        let projection = projection_of(view)?;
        self.check_detector(&projection)?;
        let pose = pose_of(pose)?;
        self.with_renderer(py, |inner| {
            on!(&mut inner.r, r => {
                let v = view_of(r, projection, &pose);
                let mut seconds = Vec::with_capacity(n);
                for _ in 0..n {
                    let t = std::time::Instant::now();
                    let (image, frame) = r.render_view_frame(&v)?;
                    seconds.push(t.elapsed().as_secs_f64());
                    std::hint::black_box((image, frame));
                }
                Ok(seconds)
            })
        })
    }

    /// For the overhead benchmark: the seconds the last render() spent in the Rust API
    /// (`Renderer::render_view_frame`), so a Python call's time minus this is what the
    /// binding added to it.
    #[getter]
    fn _last_rust_s(&self, py: Python<'_>) -> PyResult<f64> {
        self.with_renderer(py, |inner| Ok(inner.last_rust_s))
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        let devices = self.devices(py).unwrap_or_default();
        format!(
            "drr.Renderer({}, devices={:?}, max_detector=({}, {}))",
            self.backend, devices, self.max_detector[0], self.max_detector[1]
        )
    }
}
