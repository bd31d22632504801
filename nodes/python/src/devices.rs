//! Devices: `drr.devices()`, and the executors renderers run on.
//!
//! One OpenCL executor serves the whole process (the long-lived, thread-safe executor the
//! engine is built around): opened by the first renderer or `devices()` call, kept until
//! exit. Each renderer picks its devices from it.

use drr::DrrError;
use drr::engine::backend::opencl::OpenClBackend;
use drr::engine::backend::sim::{SimBackend, SimDevice};
use drr::engine::{DeviceInfo, DeviceSelector, Executor};
use parking_lot::Mutex;
use pyo3::prelude::*;
use pyo3::types::PyString;

use crate::errors::{to_py, value_error};

static OPENCL: Mutex<Option<Executor<OpenClBackend>>> = Mutex::new(None);

/// The process's OpenCL executor (opened on first use; a failure is not remembered, so a
/// runtime installed meanwhile is found next time).
pub fn opencl() -> Result<Executor<OpenClBackend>, DrrError> {
    let mut slot = OPENCL.lock();
    if let Some(e) = &*slot {
        return Ok(e.clone());
    }
    let exec = drr::open_opencl(&|_| true)?;
    *slot = Some(exec.clone());
    Ok(exec)
}

/// drr's CPU reference kernels on the simulated backend: no OpenCL needed, slow.
pub fn reference() -> Executor<SimBackend> {
    drr::open_simulated(vec![SimDevice::cpu("CPU reference")])
}

/// What a renderer's `devices=` asks for.
#[derive(Clone)]
pub enum Choice {
    /// "all": as `drr render` without --devices (the graph's placement, else every device).
    Default,
    /// Some devices, by index, type or part of a name.
    Some(Vec<DeviceSelector>),
    /// "reference": the CPU reference kernels, no OpenCL.
    Reference,
}

/// Reads `devices=`: "all", "reference", a comma-separated list as `--devices` takes
/// ("0,2", "gpu,cpu"), or a list of indices and words.
pub fn choice(obj: &Bound<'_, PyAny>) -> PyResult<Choice> {
    if let Ok(s) = obj.cast::<PyString>() {
        let s = s.to_cow()?;
        return match s.trim().to_ascii_lowercase().as_str() {
            "all" => Ok(Choice::Default),
            "reference" => Ok(Choice::Reference),
            _ => drr::render::parse_device_list(&s)
                .map(Choice::Some)
                .map_err(|e| value_error(format!("devices: {e}"))),
        };
    }
    let bad = || {
        value_error(
            "devices: expected \"all\", \"reference\", \"0,2\", \"gpu\" or a list of indices and names",
        )
    };
    let mut out = Vec::new();
    for item in obj.try_iter().map_err(|_| bad())? {
        let item = item?;
        if let Ok(i) = item.extract::<usize>() {
            out.push(DeviceSelector::Index(i));
        } else if let Ok(s) = item.extract::<String>() {
            out.push(drr::render::device_selector(&s));
        } else {
            return Err(bad());
        }
    }
    if out.is_empty() {
        return Err(bad());
    }
    Ok(Choice::Some(out))
}

/// One OpenCL device, as `drr devices` lists it.
#[pyclass(name = "Device", module = "drr", frozen, get_all)]
pub struct PyDevice {
    /// Index, as `devices=` takes it.
    index: usize,
    /// Short label used in plans, traces and errors: "gpu0", "cpu1".
    label: String,
    name: String,
    platform: String,
    /// "gpu", "cpu", "accelerator" or "other".
    kind: String,
    memory_bytes: u64,
    max_alloc_bytes: u64,
    compute_units: u32,
    clock_mhz: u32,
    /// Rays per second in a short calibration render on the device alone (None when not
    /// calibrated, or when it failed): what load-balanced bricks are sized by.
    rays_per_s: Option<f64>,
    /// Compute units x clock x lanes: the estimate used where calibration is missing.
    nominal_rate: f64,
}

#[pymethods]
impl PyDevice {
    fn __repr__(&self) -> String {
        format!(
            "drr.Device({} \"{}\", {} MiB{})",
            self.label,
            self.name,
            self.memory_bytes >> 20,
            self.rays_per_s
                .map_or(String::new(), |r| format!(", {r:.3e} rays/s"))
        )
    }
}

fn device(d: &DeviceInfo, rays_per_s: Option<f64>) -> PyDevice {
    PyDevice {
        index: d.id.0,
        label: d.label(),
        name: d.name.clone(),
        platform: d.platform.clone(),
        kind: d.kind.to_string(),
        memory_bytes: d.global_mem_bytes,
        max_alloc_bytes: d.max_alloc_bytes,
        compute_units: d.compute_units,
        clock_mhz: d.clock_mhz,
        rays_per_s,
        nominal_rate: d.nominal_rate(),
    }
}

/// Every OpenCL device, with its calibrated speed when `calibrate` (a short render on each,
/// as `drr devices` does).
#[pyfunction]
#[pyo3(signature = (calibrate=true))]
pub fn devices(py: Python<'_>, calibrate: bool) -> PyResult<Vec<PyDevice>> {
    let listed = py.detach(|| -> Result<Vec<PyDevice>, DrrError> {
        let exec = opencl()?;
        if !calibrate {
            return Ok(exec.devices().iter().map(|d| device(d, None)).collect());
        }
        Ok(drr::render::calibrate(&exec, exec.devices())
            .iter()
            .map(|r| device(&r.device, r.rays_per_s))
            .collect())
    });
    listed.map_err(|e| to_py(py, e))
}
