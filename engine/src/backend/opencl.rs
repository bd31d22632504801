//! The OpenCL backend: the only code in drr that touches `opencl3`.
//!
//! One context per platform (so devices of one platform share memory and events), in-order
//! profiling queues per device (compute ones, made as the plan asks for them, and a transfer
//! one), and programs built once per device and build options, then cached.

use std::collections::HashMap;
use std::ffi::c_void;
use std::ptr;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use opencl3::command_queue::{self as cq, CL_QUEUE_PROFILING_ENABLE, CommandQueue};
use opencl3::context::Context;
use opencl3::device::{
    CL_DEVICE_TYPE_ACCELERATOR, CL_DEVICE_TYPE_ALL, CL_DEVICE_TYPE_CPU, CL_DEVICE_TYPE_GPU,
    CL_FP_CORRECTLY_ROUNDED_DIVIDE_SQRT, Device,
};
use opencl3::event::Event;
use opencl3::kernel::Kernel;
use opencl3::memory::{
    Buffer, CL_FLOAT, CL_HALF_FLOAT, CL_MEM_OBJECT_IMAGE3D, CL_MEM_READ_WRITE, CL_R, CL_RGBA,
    CL_SNORM_INT16, CL_UNORM_INT16, ClMem, Image,
};
use opencl3::program::Program;
use opencl3::types::{CL_NON_BLOCKING, cl_event, cl_image_desc, cl_image_format, cl_mem};
use parking_lot::Mutex;

use super::{Backend, BackendError, BuildObserver, BuildRecord, DeviceArg, DeviceOp, DeviceTiming};
use crate::device::{ContextId, DeviceId, DeviceInfo, DeviceKind, Lane, MAX_COMPUTE_QUEUES};
use crate::kernel::{KernelDef, build_options};
use crate::mem::{ImageFormat, MemDesc};

pub enum ClMemory {
    Buffer(Buffer<u8>, Held),
    Image(Image, Held),
}

/// Bytes a memory object counts against its device while it lives (for `DRR_FAULT` `oom`).
pub struct Held {
    bytes: u64,
    in_use: Arc<AtomicU64>,
}

impl Drop for Held {
    fn drop(&mut self) {
        self.in_use.fetch_sub(self.bytes, Ordering::Relaxed);
    }
}

// SAFETY: OpenCL memory objects may be used from any thread (the API is thread-safe except
// clSetKernelArg, which we serialise per kernel object).
unsafe impl Sync for ClMemory {}
unsafe impl Send for ClMemory {}

impl ClMemory {
    fn raw(&self) -> cl_mem {
        match self {
            ClMemory::Buffer(b, _) => b.get(),
            ClMemory::Image(i, _) => i.get(),
        }
    }
}

/// (program file, build options, entry point).
type KernelKey = (&'static str, String, &'static str);

struct ClDevice {
    info: DeviceInfo,
    /// Build options every program gets on this device.
    base_options: String,
    device: Device,
    context: Arc<Context>,
    /// [`MAX_COMPUTE_QUEUES`] of them: `info.compute_queues` made when opened, the others
    /// when a plan that asks for more first uses them.
    compute: Vec<OnceLock<CommandQueue>>,
    transfer: CommandQueue,
    /// Programs by (file, build options); kernels by (file, options, entry).
    programs: Mutex<HashMap<(&'static str, String), Arc<Program>>>,
    kernels: Mutex<HashMap<KernelKey, Arc<Mutex<Kernel>>>>,
    /// Bytes of the memory objects alive on this device.
    in_use: Arc<AtomicU64>,
    /// Set once an injected `lost` fault fires: every later call fails.
    lost: AtomicBool,
}

pub struct OpenClBackend {
    devices: Vec<ClDevice>,
    infos: Vec<DeviceInfo>,
    /// Injected faults, each with how many matching commands it has seen.
    faults: Vec<(InjectedFault, AtomicUsize)>,
    /// Every program built, with its time and log (see [`Backend::builds`]).
    builds: Mutex<Vec<BuildRecord>>,
    build_observer: Mutex<Option<Arc<dyn BuildObserver>>>,
}

/// Longest a wait on GPU commands polls before it blocks (see `Backend::wait`).
const POLL: std::time::Duration = std::time::Duration::from_millis(2);

/// Compute queues a device gets unless the plan asks for more (a graph's
/// `placement: (compute_queues: N)`): one. Two ran the README's sweep 8% slower on an H100
/// (not profiled; the march there is bound by memory, which two marches at once only share),
/// and PoCL's devices run every queue's kernels on one thread pool.
const DEFAULT_COMPUTE_QUEUES: u8 = 1;

/// Why [`OpenClBackend::open`] failed.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// `DRR_FAULT` does not parse, or names a device that was not opened: bad input.
    #[error("{0}")]
    Fault(String),
    /// No runtime, no device, or a context or queue that could not be made.
    #[error(transparent)]
    Backend(#[from] BackendError),
}

/// The environment variable [`OpenClBackend::open`] reads faults from (see [`InjectedFault`]).
pub const FAULT_ENV: &str = "DRR_FAULT";

/// A fault the OpenCL backend injects, so the recovery paths can be tested on real devices.
/// `DRR_FAULT` lists them, separated by `;`, each as comma-separated `key=value` or flags:
///
/// - `device=1,kernel=march,after=3`: launches of `march` (or a variant `march_*`) on device 1
///   fail after 3 that run;
/// - `device=1,kernel=march,skip`: they do nothing instead (their outputs stay as they were);
/// - `device=1,lost,after=20`: device 1 is lost after 20 commands (with `kernel=E`: after 20
///   launches of `E`); every later allocation and command fails with `CL_DEVICE_NOT_AVAILABLE`;
/// - `device=0,oom=1000000`: allocations that would take device 0's memory objects above
///   1000000 B fail with `CL_MEM_OBJECT_ALLOCATION_FAILURE`.
///
/// Devices are numbered as the opened backend numbers them (`cpu1` is device 1).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InjectedFault {
    pub device: usize,
    pub kind: FaultKind,
    /// Matching commands that run normally before the fault fires.
    pub after: usize,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FaultKind {
    KernelFails {
        entry: String,
    },
    KernelSkips {
        entry: String,
    },
    /// `entry`: only launches of this kernel count towards `after`.
    Lost {
        entry: Option<String>,
    },
    OutOfMemory {
        limit_bytes: u64,
    },
}

const FAULT_KEYS: &[&str] = &["device", "kernel", "after", "skip", "lost", "oom"];

impl InjectedFault {
    /// Parses `DRR_FAULT`'s syntax; the error names the bad entry.
    pub fn parse_list(text: &str) -> Result<Vec<InjectedFault>, String> {
        text.split(';')
            .map(str::trim)
            .filter(|f| !f.is_empty())
            .map(InjectedFault::parse)
            .collect()
    }

    fn parse(text: &str) -> Result<InjectedFault, String> {
        let bad = |m: String| format!("{FAULT_ENV} fault `{text}`: {m}");
        let number = |k: &str, v: Option<&str>| {
            v.and_then(|v| v.trim().parse::<u64>().ok())
                .ok_or_else(|| bad(format!("`{k}` needs a whole number")))
        };
        let (mut device, mut kernel, mut after, mut skip, mut lost, mut oom) =
            (None, None, 0, false, false, None);
        for item in text.split(',').map(str::trim).filter(|i| !i.is_empty()) {
            let (k, v) = match item.split_once('=') {
                Some((k, v)) => (k.trim(), Some(v.trim())),
                None => (item, None),
            };
            match k {
                "device" => device = Some(number(k, v)? as usize),
                "kernel" => {
                    kernel = Some(
                        v.filter(|v| !v.is_empty())
                            .ok_or_else(|| bad("`kernel` needs a name".into()))?,
                    )
                }
                "after" => after = number(k, v)? as usize,
                "skip" => skip = true,
                "lost" => lost = true,
                "oom" => oom = Some(number(k, v)?),
                _ => {
                    return Err(bad(format!(
                        "unknown key `{k}`; keys: {}",
                        FAULT_KEYS.join(", ")
                    )));
                }
            }
        }
        let device = device.ok_or_else(|| bad("`device` is missing".into()))?;
        let kind = match (kernel, skip, lost, oom) {
            (_, _, true, None) if !skip => FaultKind::Lost {
                entry: kernel.map(str::to_string),
            },
            (None, false, false, Some(limit_bytes)) => FaultKind::OutOfMemory { limit_bytes },
            (Some(e), true, false, None) => FaultKind::KernelSkips {
                entry: e.to_string(),
            },
            (Some(e), false, false, None) => FaultKind::KernelFails {
                entry: e.to_string(),
            },
            _ => {
                return Err(bad(
                    "give one of `kernel=E` (with `skip` or not), `lost` or `oom=BYTES`".into(),
                ));
            }
        };
        Ok(InjectedFault {
            device,
            kind,
            after,
        })
    }
}

/// An OpenCL error code with its name.
fn cl_error(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Maps an OpenCL error to what it means for the plan: out of memory is recoverable (fall back
/// to smaller bricks or other devices); a lost device is re-planned around.
fn classify(device: &str, what: &str, code: i32, text: String) -> BackendError {
    match code {
        // CL_MEM_OBJECT_ALLOCATION_FAILURE, CL_OUT_OF_RESOURCES, CL_OUT_OF_HOST_MEMORY,
        // CL_INVALID_BUFFER_SIZE, CL_INVALID_IMAGE_SIZE
        -4 | -5 | -6 | -61 | -40 => BackendError::OutOfMemory {
            device: device.into(),
            detail: format!("{what}: {text}"),
        },
        // CL_DEVICE_NOT_AVAILABLE
        -2 => BackendError::DeviceLost {
            device: device.into(),
            detail: format!("{what}: {text}"),
        },
        _ => BackendError::Other(format!("{what} on {device}: {text}")),
    }
}

fn kind_of(t: u64) -> DeviceKind {
    if t & CL_DEVICE_TYPE_GPU != 0 {
        DeviceKind::Gpu
    } else if t & CL_DEVICE_TYPE_CPU != 0 {
        DeviceKind::Cpu
    } else if t & CL_DEVICE_TYPE_ACCELERATOR != 0 {
        DeviceKind::Accelerator
    } else {
        DeviceKind::Other
    }
}

fn describe(id: DeviceId, context: ContextId, platform: &str, d: &Device) -> DeviceInfo {
    DeviceInfo {
        id,
        context,
        platform: platform.to_string(),
        name: d.name().unwrap_or_default().trim().to_string(),
        vendor: d.vendor().unwrap_or_default().trim().to_string(),
        version: d.version().unwrap_or_default().trim().to_string(),
        kind: kind_of(d.dev_type().unwrap_or(0)),
        compute_units: d.max_compute_units().unwrap_or(1),
        clock_mhz: d.max_clock_frequency().unwrap_or(0),
        global_mem_bytes: d.global_mem_size().unwrap_or(0),
        max_alloc_bytes: d.max_mem_alloc_size().unwrap_or(0),
        image_support: d.image_support().unwrap_or(false),
        image3d_max: [
            d.image3d_max_width().unwrap_or(0),
            d.image3d_max_height().unwrap_or(0),
            d.image3d_max_depth().unwrap_or(0),
        ],
        fp64: d.double_fp_config().unwrap_or(0) != 0,
        compute_queues: 1,
    }
}

const NO_RUNTIME: &str = "no OpenCL platform found (is libOpenCL.so.1 installed, with a driver?); on Debian: apt-get install ocl-icd-libopencl1 pocl-opencl-icd";

/// Every OpenCL device on every platform, in platform order, without creating contexts.
pub fn probe() -> Result<Vec<DeviceInfo>, BackendError> {
    let platforms = opencl3::platform::get_platforms().unwrap_or_default();
    if platforms.is_empty() {
        return Err(BackendError::Other(NO_RUNTIME.into()));
    }
    let mut out = Vec::new();
    for (p, platform) in platforms.iter().enumerate() {
        let pname = platform.name().unwrap_or_default();
        for id in platform.get_devices(CL_DEVICE_TYPE_ALL).unwrap_or_default() {
            let d = Device::new(id);
            out.push(describe(DeviceId(out.len()), ContextId(p), &pname, &d));
        }
    }
    Ok(out)
}

#[allow(deprecated)]
fn make_queue(context: &Context, device: &Device) -> Result<CommandQueue, String> {
    // SAFETY: the context and device are valid for the duration of the call.
    unsafe {
        CommandQueue::create_with_properties(context, device.id(), CL_QUEUE_PROFILING_ENABLE, 0)
            .or_else(|_| CommandQueue::create(context, device.id(), CL_QUEUE_PROFILING_ENABLE))
            .map_err(cl_error)
    }
}

impl OpenClBackend {
    /// Opens the devices `keep` selects (by their index in [`probe`]'s list); device ids in
    /// the backend are renumbered from 0 in that order. Faults listed in `DRR_FAULT` are
    /// injected (see [`InjectedFault`]).
    pub fn open(keep: &dyn Fn(&DeviceInfo) -> bool) -> Result<OpenClBackend, OpenError> {
        let faults = match std::env::var(FAULT_ENV) {
            Ok(text) => InjectedFault::parse_list(&text).map_err(OpenError::Fault)?,
            Err(_) => Vec::new(),
        };
        OpenClBackend::open_with_faults(keep, faults)
    }

    /// As [`OpenClBackend::open`], injecting `faults` (and ignoring `DRR_FAULT`).
    pub fn open_with_faults(
        keep: &dyn Fn(&DeviceInfo) -> bool,
        faults: Vec<InjectedFault>,
    ) -> Result<OpenClBackend, OpenError> {
        let all = probe()?;
        let platforms = opencl3::platform::get_platforms()
            .map_err(|_| BackendError::Other(NO_RUNTIME.into()))?;
        let mut devices = Vec::new();
        let mut next_ctx = 0;
        // Probe order is platform-major, so walking the platforms again visits `all` in order.
        let mut global = 0;
        for platform in &platforms {
            let pname = platform.name().unwrap_or_default();
            let ids = platform.get_devices(CL_DEVICE_TYPE_ALL).unwrap_or_default();
            let mut selected = Vec::new();
            for id in ids {
                if all.get(global).is_some_and(keep) {
                    selected.push(id);
                }
                global += 1;
            }
            if selected.is_empty() {
                continue;
            }
            let context = Arc::new(
                Context::from_devices(&selected, &[], None, ptr::null_mut()).map_err(|e| {
                    BackendError::Other(format!("creating a context on {pname}: {}", cl_error(e)))
                })?,
            );
            let ctx_id = ContextId(next_ctx);
            next_ctx += 1;
            for id in selected {
                let device = Device::new(id);
                let mut info = describe(DeviceId(devices.len()), ctx_id, &pname, &device);
                info.compute_queues = DEFAULT_COMPUTE_QUEUES;
                let label = info.label();
                let compute: Vec<OnceLock<CommandQueue>> =
                    (0..MAX_COMPUTE_QUEUES).map(|_| OnceLock::new()).collect();
                for q in &compute[..info.compute_queues as usize] {
                    let made = make_queue(&context, &device).map_err(|e| {
                        BackendError::Other(format!("creating a queue on {label}: {e}"))
                    })?;
                    let _ = q.set(made);
                }
                let transfer = make_queue(&context, &device).map_err(|e| {
                    BackendError::Other(format!("creating a queue on {label}: {e}"))
                })?;
                // Correctly rounded division and square root (and no contraction, set in each
                // kernel) make buffer kernels agree with their Rust mirrors to the last bit.
                let strict = device.single_fp_config().unwrap_or(0)
                    & CL_FP_CORRECTLY_ROUNDED_DIVIDE_SQRT
                    != 0;
                let base_options = if strict {
                    " -cl-fp32-correctly-rounded-divide-sqrt".to_string()
                } else {
                    String::new()
                };
                devices.push(ClDevice {
                    info,
                    base_options,
                    device,
                    context: context.clone(),
                    compute,
                    transfer,
                    programs: Mutex::new(HashMap::new()),
                    kernels: Mutex::new(HashMap::new()),
                    in_use: Arc::new(AtomicU64::new(0)),
                    lost: AtomicBool::new(false),
                });
            }
        }
        if devices.is_empty() {
            return Err(
                BackendError::Other("no OpenCL device matched the selection".into()).into(),
            );
        }
        if let Some(f) = faults.iter().find(|f| f.device >= devices.len()) {
            return Err(OpenError::Fault(format!(
                "{FAULT_ENV}: device {} does not exist ({} opened)",
                f.device,
                devices.len()
            )));
        }
        let infos = devices.iter().map(|d| d.info.clone()).collect();
        let faults = faults
            .into_iter()
            .map(|f| (f, AtomicUsize::new(0)))
            .collect();
        Ok(OpenClBackend {
            devices,
            infos,
            faults,
            builds: Mutex::new(Vec::new()),
            build_observer: Mutex::new(None),
        })
    }

    /// Builds `kernel` with `defines` on `device` (as a launch would, cached), so build errors
    /// can be seen before a frame.
    pub fn build(
        &self,
        device: DeviceId,
        kernel: &'static KernelDef,
        defines: &[(&'static str, String)],
    ) -> Result<(), BackendError> {
        self.kernel(device, kernel, defines).map(|_| ())
    }

    /// Bytes of the memory objects alive on `device`.
    pub fn allocated_bytes(&self, device: DeviceId) -> u64 {
        self.devices[device.0].in_use.load(Ordering::Relaxed)
    }

    /// Applies the injected faults to a command on `d` (`entry`: the kernel it launches).
    /// Ok(true): skip the command.
    fn inject(&self, d: DeviceId, entry: Option<&str>) -> Result<bool, BackendError> {
        let dev = &self.devices[d.0];
        let mut skip = false;
        for (f, seen) in self.faults.iter().filter(|(f, _)| f.device == d.0) {
            let fires = |e: &Option<String>| match e {
                Some(e) => entry
                    .is_some_and(|x| super::fault_names_entry(e, x))
                    .then(|| seen.fetch_add(1, Ordering::Relaxed) >= f.after),
                None => Some(seen.fetch_add(1, Ordering::Relaxed) >= f.after),
            };
            match &f.kind {
                FaultKind::Lost { entry: e } => {
                    if fires(e) == Some(true) {
                        dev.lost.store(true, Ordering::Relaxed);
                    }
                }
                FaultKind::KernelFails { entry: e } => {
                    if fires(&Some(e.clone())) == Some(true) {
                        return Err(BackendError::Other(format!(
                            "{e} on {}: failure injected by {FAULT_ENV}",
                            dev.info.label()
                        )));
                    }
                }
                FaultKind::KernelSkips { entry: e } => {
                    skip |= fires(&Some(e.clone())) == Some(true)
                }
                FaultKind::OutOfMemory { .. } => {}
            }
        }
        if dev.lost.load(Ordering::Relaxed) {
            return Err(self.lost_error(d));
        }
        Ok(skip)
    }

    /// The queue of `e` where that is a queue of a device other than a CPU.
    fn gpu_queue(&self, e: &Event) -> Option<&CommandQueue> {
        let q = e.command_queue().ok()?;
        self.devices
            .iter()
            .filter(|d| d.info.kind != DeviceKind::Cpu)
            .flat_map(|d| {
                d.compute
                    .iter()
                    .filter_map(OnceLock::get)
                    .chain([&d.transfer])
            })
            .find(|c| c.get() == q)
    }

    fn lost_error(&self, d: DeviceId) -> BackendError {
        BackendError::DeviceLost {
            device: self.devices[d.0].info.label(),
            detail: format!("CL_DEVICE_NOT_AVAILABLE (injected by {FAULT_ENV})"),
        }
    }

    /// The queue of `lane` on device `d`, made on first use for a compute lane the plan gives
    /// out beyond the device's default.
    fn queue(&self, d: DeviceId, lane: Lane) -> Result<&CommandQueue, BackendError> {
        let dev = &self.devices[d.0];
        let slot = match lane {
            Lane::Compute(k) => dev.compute.get(k as usize).ok_or_else(|| {
                BackendError::Other(format!(
                    "compute queue {k} of {}: a device has at most {MAX_COMPUTE_QUEUES}",
                    dev.info.label()
                ))
            })?,
            Lane::Transfer => return Ok(&dev.transfer),
        };
        if let Some(q) = slot.get() {
            return Ok(q);
        }
        let made = make_queue(&dev.context, &dev.device).map_err(|e| {
            BackendError::Other(format!("creating a queue on {}: {e}", dev.info.label()))
        })?;
        // Only the device's worker enqueues on it; were another to win, its queue serves.
        let _ = slot.set(made);
        Ok(slot.get().expect("set just now"))
    }

    /// The kernel for `def` built with `defines` on device `d`, built on first use.
    fn kernel(
        &self,
        d: DeviceId,
        def: &'static KernelDef,
        defines: &[(&'static str, String)],
    ) -> Result<Arc<Mutex<Kernel>>, BackendError> {
        let dev = &self.devices[d.0];
        let options = build_options(defines) + &dev.base_options;
        let key = (def.program.file, options.clone(), def.entry);
        if let Some(k) = dev.kernels.lock().get(&key) {
            return Ok(k.clone());
        }
        let program = {
            let mut programs = dev.programs.lock();
            match programs.get(&(def.program.file, options.clone())) {
                Some(p) => p.clone(),
                None => {
                    let label = dev.info.label();
                    let mut p = Program::create_from_source(&dev.context, &def.program.labelled())
                        .map_err(|e| {
                            BackendError::Other(format!(
                                "creating program {}: {}",
                                def.program.file,
                                cl_error(e)
                            ))
                        })?;
                    let observer = self.build_observer.lock().clone();
                    if let Some(o) = &observer {
                        o.started(d, def.program.file);
                    }
                    let started = std::time::Instant::now();
                    let built = p.build(&[dev.device.id()], &options);
                    let wall_ns = started.elapsed().as_nanos() as u64;
                    if let Some(o) = &observer {
                        o.finished(d, def.program.file);
                    }
                    let log = p.get_build_log(dev.device.id()).unwrap_or_default();
                    if let Err(e) = built {
                        return Err(BackendError::Build {
                            file: def.program.file.to_string(),
                            device: format!("{label} ({})", dev.info.name),
                            log: if log.trim().is_empty() {
                                cl_error(e)
                            } else {
                                log.trim().to_string()
                            },
                        });
                    }
                    self.builds.lock().push(BuildRecord {
                        device: d,
                        program: def.program.file,
                        options: options.trim().to_string(),
                        started,
                        wall_ns,
                        log: log.trim().to_string(),
                    });
                    let p = Arc::new(p);
                    programs.insert((def.program.file, options.clone()), p.clone());
                    p
                }
            }
        };
        let k = Arc::new(Mutex::new(Kernel::create(&program, def.entry).map_err(
            |e| {
                BackendError::Other(format!(
                    "kernel {} in {}: {}",
                    def.entry,
                    def.program.file,
                    cl_error(e)
                ))
            },
        )?));
        dev.kernels.lock().insert(key, k.clone());
        Ok(k)
    }
}

fn image_format(f: ImageFormat) -> cl_image_format {
    let (order, ty) = match f {
        ImageFormat::R32F => (CL_R, CL_FLOAT),
        ImageFormat::R16Unorm => (CL_R, CL_UNORM_INT16),
        ImageFormat::R16Snorm => (CL_R, CL_SNORM_INT16),
        ImageFormat::Rgba16F => (CL_RGBA, CL_HALF_FLOAT),
        ImageFormat::R16F => (CL_R, CL_HALF_FLOAT),
    };
    cl_image_format {
        image_channel_order: order,
        image_channel_data_type: ty,
    }
}

fn events(wait: &[Arc<Event>]) -> Vec<cl_event> {
    wait.iter().map(|e| e.get()).collect()
}

/// Leak checks for long-running embedders (tests/soak.rs).
impl OpenClBackend {
    /// Per device, the OpenCL reference counts of its context, of its compute queues (summed)
    /// and of its transfer queue. Memory objects, programs and queues hold their context, and
    /// commands in flight hold their queue, so counts that stay put over many frames mean no
    /// object leaks. (The counts are for debugging only: another thread may change them as
    /// they are read.)
    pub fn reference_counts(&self) -> Vec<[u32; 3]> {
        let count = |r: opencl3::Result<u32>| r.unwrap_or(0);
        self.devices
            .iter()
            .map(|d| {
                [
                    count(d.context.reference_count()),
                    d.compute
                        .iter()
                        .filter_map(OnceLock::get)
                        .map(|q| count(q.reference_count()))
                        .sum(),
                    count(d.transfer.reference_count()),
                ]
            })
            .collect()
    }
}

impl Backend for OpenClBackend {
    type Mem = ClMemory;
    type Event = Arc<Event>;

    fn name(&self) -> &'static str {
        "opencl"
    }

    fn devices(&self) -> &[DeviceInfo] {
        &self.infos
    }

    fn alloc(
        &self,
        device: DeviceId,
        desc: &MemDesc,
        label: &str,
    ) -> Result<Self::Mem, BackendError> {
        let dev = &self.devices[device.0];
        let dlabel = dev.info.label();
        let what = format!("allocating {label} ({} B)", desc.bytes());
        if dev.lost.load(Ordering::Relaxed) {
            return Err(self.lost_error(device));
        }
        let bytes = desc.bytes() as u64;
        let in_use = dev.in_use.fetch_add(bytes, Ordering::Relaxed);
        let held = Held {
            bytes,
            in_use: dev.in_use.clone(),
        };
        for (f, _) in self.faults.iter().filter(|(f, _)| f.device == device.0) {
            if let FaultKind::OutOfMemory { limit_bytes } = f.kind {
                if in_use + bytes > limit_bytes {
                    let text = format!(
                        "CL_MEM_OBJECT_ALLOCATION_FAILURE ({in_use} B in use, {FAULT_ENV} allows {limit_bytes} B)"
                    );
                    return Err(classify(&dlabel, &what, -4, text));
                }
            }
        }
        match *desc {
            MemDesc::Buffer { bytes } => {
                // SAFETY: no host pointer is passed.
                let b = unsafe {
                    Buffer::<u8>::create(
                        &dev.context,
                        CL_MEM_READ_WRITE,
                        bytes.max(1),
                        ptr::null_mut(),
                    )
                }
                .map_err(|e| classify(&dlabel, &what, e.0, cl_error(e)))?;
                Ok(ClMemory::Buffer(b, held))
            }
            MemDesc::Image3d { dims, format } => {
                let fmt = image_format(format);
                let desc = cl_image_desc {
                    image_type: CL_MEM_OBJECT_IMAGE3D,
                    image_width: dims[0],
                    image_height: dims[1],
                    image_depth: dims[2],
                    image_array_size: 1,
                    image_row_pitch: 0,
                    image_slice_pitch: 0,
                    num_mip_levels: 0,
                    num_samples: 0,
                    buffer: ptr::null_mut(),
                };
                // SAFETY: format and descriptor outlive the call; no host pointer.
                let i = unsafe {
                    Image::create(
                        &dev.context,
                        CL_MEM_READ_WRITE,
                        &fmt,
                        &desc,
                        ptr::null_mut(),
                    )
                }
                .map_err(|e| classify(&dlabel, &what, e.0, cl_error(e)))?;
                Ok(ClMemory::Image(i, held))
            }
        }
    }

    unsafe fn enqueue(
        &self,
        device: DeviceId,
        lane: Lane,
        op: DeviceOp<'_, Self::Mem>,
        wait: &[Self::Event],
    ) -> Result<Self::Event, BackendError> {
        let q = self.queue(device, lane)?;
        let dlabel = self.devices[device.0].info.label();
        let w = events(wait);
        let wl = if w.is_empty() {
            ptr::null()
        } else {
            w.as_ptr()
        };
        let nw = w.len() as u32;
        let qr = q.get();
        let cl_err = |what: &str, code: i32| {
            classify(
                &dlabel,
                what,
                code,
                opencl3::error_codes::ClError(code).to_string(),
            )
        };
        let entry = match &op {
            DeviceOp::Launch { kernel, .. } => Some(kernel.entry),
            _ => None,
        };
        if !self.faults.is_empty() && self.inject(device, entry)? {
            // An injected skip: a marker stands in for the kernel, which never runs.
            // SAFETY: the wait list holds live events of this context.
            let ev = unsafe { cq::enqueue_marker_with_wait_list(qr, nw, wl) }
                .map_err(|c| cl_err("marker", c))?;
            return Ok(Arc::new(Event::new(ev)));
        }
        // SAFETY (all arms): memory objects are alive for the call; host pointers stay valid
        // until the event completes, as the caller promises. Raw entry points are used because
        // the safe wrappers want `&mut` to objects the API itself treats as shared handles.
        let ev: cl_event = unsafe {
            match op {
                DeviceOp::Upload {
                    dst,
                    dst_desc,
                    src,
                    len,
                } => match (dst, dst_desc) {
                    (ClMemory::Buffer(..), _) => cq::enqueue_write_buffer(
                        qr,
                        dst.raw(),
                        CL_NON_BLOCKING,
                        0,
                        len,
                        src as *const c_void,
                        nw,
                        wl,
                    )
                    .map_err(|c| cl_err("upload", c))?,
                    (ClMemory::Image(..), MemDesc::Image3d { dims, .. }) => {
                        let origin = [0usize; 3];
                        cq::enqueue_write_image(
                            qr,
                            dst.raw(),
                            CL_NON_BLOCKING,
                            origin.as_ptr(),
                            dims.as_ptr(),
                            0,
                            0,
                            src as *mut c_void,
                            nw,
                            wl,
                        )
                        .map_err(|c| cl_err("image upload", c))?
                    }
                    _ => {
                        return Err(BackendError::Other(
                            "upload: image without image description".into(),
                        ));
                    }
                },
                DeviceOp::Download { src, dst, len } => match src {
                    ClMemory::Buffer(..) => cq::enqueue_read_buffer(
                        qr,
                        src.raw(),
                        CL_NON_BLOCKING,
                        0,
                        len,
                        dst as *mut c_void,
                        nw,
                        wl,
                    )
                    .map_err(|c| cl_err("download", c))?,
                    ClMemory::Image(..) => {
                        return Err(BackendError::Other(
                            "downloading a 3D image is not supported".into(),
                        ));
                    }
                },
                DeviceOp::Copy {
                    src,
                    dst,
                    dst_desc,
                    bytes,
                    ..
                } => match (src, dst) {
                    (ClMemory::Buffer(..), ClMemory::Buffer(..)) => {
                        cq::enqueue_copy_buffer(qr, src.raw(), dst.raw(), 0, 0, bytes, nw, wl)
                            .map_err(|c| cl_err("copy", c))?
                    }
                    (ClMemory::Buffer(..), ClMemory::Image(..)) => {
                        let MemDesc::Image3d { dims, .. } = dst_desc else {
                            return Err(BackendError::Other(
                                "copy into an image without image description".into(),
                            ));
                        };
                        let origin = [0usize; 3];
                        cq::enqueue_copy_buffer_to_image(
                            qr,
                            src.raw(),
                            dst.raw(),
                            0,
                            origin.as_ptr(),
                            dims.as_ptr(),
                            nw,
                            wl,
                        )
                        .map_err(|c| cl_err("buffer to image copy", c))?
                    }
                    _ => {
                        return Err(BackendError::Other(
                            "unsupported copy between images".into(),
                        ));
                    }
                },
                DeviceOp::Launch {
                    kernel,
                    defines,
                    args,
                    global,
                    local,
                } => {
                    let k = self.kernel(device, kernel, defines)?;
                    // Arguments and launch under one lock: clSetKernelArg is not thread-safe.
                    let k = k.lock();
                    for (i, a) in args.iter().enumerate() {
                        let i = i as u32;
                        let r = match a {
                            DeviceArg::Mem(m, _) => k.set_arg(i, &m.raw()),
                            DeviceArg::U32(v) => k.set_arg(i, v),
                            DeviceArg::I32(v) => k.set_arg(i, v),
                            DeviceArg::F32(v) => k.set_arg(i, v),
                            DeviceArg::F32x4(v) => k.set_arg(i, v),
                            DeviceArg::I32x4(v) => k.set_arg(i, v),
                        };
                        r.map_err(|e| {
                            BackendError::Other(format!(
                                "{} argument {i}: {}",
                                kernel.entry,
                                cl_error(e)
                            ))
                        })?;
                    }
                    let dims = if global[2] > 1 {
                        3
                    } else if global[1] > 1 {
                        2
                    } else {
                        1
                    };
                    let max_wg = k
                        .get_work_group_size(self.devices[device.0].device.id())
                        .unwrap_or(1);
                    let local = local.filter(|l| l.iter().product::<usize>() <= max_wg);
                    let mut g = global;
                    if let Some(l) = local {
                        for d in 0..3 {
                            g[d] = g[d].div_ceil(l[d]) * l[d];
                        }
                    }
                    let lp = local.as_ref().map_or(ptr::null(), |l| l.as_ptr());
                    cq::enqueue_nd_range_kernel(
                        qr,
                        k.get(),
                        dims,
                        ptr::null(),
                        g.as_ptr(),
                        lp,
                        nw,
                        wl,
                    )
                    .map_err(|c| cl_err(kernel.entry, c))?
                }
            }
        };
        Ok(Arc::new(Event::new(ev)))
    }

    fn enqueues_asynchronously(&self) -> bool {
        true
    }

    fn flush(&self, device: DeviceId, lane: Lane) -> Result<(), BackendError> {
        self.queue(device, lane)?
            .flush()
            .map_err(|e| BackendError::Other(format!("flush: {}", cl_error(e))))
    }

    fn wait(&self, events: &[Self::Event]) -> Result<(), BackendError> {
        let raw: Vec<cl_event> = events.iter().map(|e| e.get()).collect();
        if raw.is_empty() {
            return Ok(());
        }
        // Commands of GPUs are polled (yielding) for up to POLL before the blocking wait: in
        // H100 traces the host sum of a tile started about 0.2 ms after the tile's download
        // had ended, twice a frame. CPU devices are not polled: that would take a core from
        // the device itself.
        let queues: Option<Vec<&CommandQueue>> = events.iter().map(|e| self.gpu_queue(e)).collect();
        if let Some(queues) = queues {
            // A command nobody else waits on may not be flushed yet (the blocking wait would);
            // what fails here, the wait below reports.
            for q in queues {
                let _ = q.flush();
            }
            let t = std::time::Instant::now();
            while t.elapsed() < POLL
                && events
                    .iter()
                    .any(|e| e.command_execution_status().is_ok_and(|s| s.0 > 0))
            {
                std::thread::yield_now();
            }
        }
        let r = opencl3::event::wait_for_events(&raw);
        for e in events {
            let status = e.command_execution_status().map(|s| s.0).unwrap_or(-1);
            if status < 0 {
                return Err(classify(
                    "device",
                    "command",
                    status,
                    format!("execution status {status}"),
                ));
            }
        }
        r.map_err(|e| BackendError::Other(format!("waiting for events: {}", cl_error(e))))
    }

    fn timing(&self, e: &Self::Event) -> Option<DeviceTiming> {
        Some(DeviceTiming {
            queued_ns: e.profiling_command_queued().ok()?,
            submit_ns: e.profiling_command_submit().ok()?,
            start_ns: e.profiling_command_start().ok()?,
            end_ns: e.profiling_command_end().ok()?,
        })
    }

    fn builds(&self) -> Vec<BuildRecord> {
        self.builds.lock().clone()
    }

    fn observe_builds(&self, observer: Option<Arc<dyn BuildObserver>>) {
        *self.build_observer.lock() = observer;
    }
}
