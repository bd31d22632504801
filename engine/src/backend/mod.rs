//! Backends execute device commands. The trait has associated types and static dispatch (as in
//! wgpu-hal); it only reports what nobody could foresee (out of memory, a failed build, a lost
//! device). Validation and ordering live above it.

pub mod opencl;
pub mod sim;

use std::sync::Arc;

use serde::Serialize;

use crate::device::{DeviceId, DeviceInfo, Lane};
use crate::kernel::{CpuArg, CpuLaunch, KernelDef};
use crate::mem::MemDesc;

/// OpenCL profiling timestamps of one command, in the device's clock (ns).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct DeviceTiming {
    pub queued_ns: u64,
    pub submit_ns: u64,
    pub start_ns: u64,
    pub end_ns: u64,
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BackendError {
    #[error("out of memory on {device}: {detail}")]
    OutOfMemory { device: String, detail: String },
    #[error("device {device} lost: {detail}")]
    DeviceLost { device: String, detail: String },
    #[error("kernel {file} failed to build on {device}:\n{log}")]
    Build {
        file: String,
        device: String,
        log: String,
    },
    #[error("{0}")]
    Other(String),
}

/// A program a backend built for a device: when and for how long (host clock), for traces,
/// and what the compiler said, for `--verbose`.
#[derive(Clone, Debug)]
pub struct BuildRecord {
    pub device: DeviceId,
    /// The program's file (`march.cl`).
    pub program: &'static str,
    pub options: String,
    pub started: std::time::Instant,
    pub wall_ns: u64,
    /// The compiler's build log (its warnings), trimmed; empty when it said nothing.
    pub log: String,
}

/// Told when a backend starts and ends building a program, so an app can say why its first run
/// waits (a cold compiler cache takes seconds); called on the thread that builds.
pub trait BuildObserver: Send + Sync {
    fn started(&self, device: DeviceId, program: &'static str);
    fn finished(&self, device: DeviceId, program: &'static str);
}

pub enum DeviceArg<'a, M> {
    Mem(&'a M, MemDesc),
    U32(u32),
    I32(i32),
    F32(f32),
    F32x4([f32; 4]),
    I32x4([i32; 4]),
}

pub enum DeviceOp<'a, M> {
    /// `len` bytes from host memory into the start of `dst` (a whole image for images).
    Upload {
        dst: &'a M,
        dst_desc: MemDesc,
        src: *const u8,
        len: usize,
    },
    /// The first `len` bytes of `src` into host memory.
    Download {
        src: &'a M,
        dst: *mut u8,
        len: usize,
    },
    /// Device-side copy: buffer to buffer (first `bytes`), or a buffer filling a 3D image.
    Copy {
        src: &'a M,
        src_desc: MemDesc,
        dst: &'a M,
        dst_desc: MemDesc,
        bytes: usize,
    },
    Launch {
        kernel: &'static KernelDef,
        defines: &'a [(&'static str, String)],
        args: Vec<DeviceArg<'a, M>>,
        global: [usize; 3],
        local: Option<[usize; 3]>,
    },
}

pub trait Backend: Send + Sync + 'static {
    type Mem: Send + Sync + 'static;
    type Event: Clone + Send + Sync + 'static;

    fn name(&self) -> &'static str;
    fn devices(&self) -> &[DeviceInfo];
    fn alloc(
        &self,
        device: DeviceId,
        desc: &MemDesc,
        label: &str,
    ) -> Result<Self::Mem, BackendError>;

    /// Enqueues `op` on `device`'s `lane` after `wait` (events of the same context).
    ///
    /// # Safety
    /// Host pointers in `op` must stay valid and untouched until the returned event completes.
    unsafe fn enqueue(
        &self,
        device: DeviceId,
        lane: Lane,
        op: DeviceOp<'_, Self::Mem>,
        wait: &[Self::Event],
    ) -> Result<Self::Event, BackendError>;

    fn flush(&self, device: DeviceId, lane: Lane) -> Result<(), BackendError>;

    /// Whether [`Backend::enqueue`] returns before the command completes (a real queue), so
    /// that a caller may enqueue a frame itself without waiting for it. The simulated backend
    /// runs each command inside `enqueue`.
    fn enqueues_asynchronously(&self) -> bool {
        false
    }

    /// Blocks until the events complete; errors that surface late (a kernel that faulted) are
    /// reported here.
    fn wait(&self, events: &[Self::Event]) -> Result<(), BackendError>;

    fn timing(&self, event: &Self::Event) -> Option<DeviceTiming>;

    /// Every program built so far, in the order the builds finished. A backend that compiles
    /// nothing (the simulated one) has none.
    fn builds(&self) -> Vec<BuildRecord> {
        Vec::new()
    }

    /// Sets the observer of later program builds (None: none). A backend that compiles nothing
    /// never calls it.
    fn observe_builds(&self, _observer: Option<Arc<dyn BuildObserver>>) {}
}

/// Whether an injected fault naming kernel `name` applies to entry point `entry`: the entry
/// itself and its variants `name_*` (a march runs as `march` or, on CPUs, `march_lanes`).
pub fn fault_names_entry(name: &str, entry: &str) -> bool {
    entry
        .strip_prefix(name)
        .is_some_and(|rest| rest.is_empty() || rest.starts_with('_'))
}

/// Runs a kernel's CPU reference over memory the caller has locked, returning the work it
/// reported. Shared by the host queue and the simulated backend.
pub fn run_cpu_kernel(
    kernel: &KernelDef,
    defines: &[(&'static str, String)],
    global: [usize; 3],
    args: Vec<CpuArg<'_>>,
) -> Result<u64, String> {
    let mut launch = CpuLaunch::new(global, defines, args);
    (kernel.cpu)(&mut launch)?;
    Ok(launch.work.load(std::sync::atomic::Ordering::Relaxed))
}
