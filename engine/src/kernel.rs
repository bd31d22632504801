//! Kernels: an OpenCL C entry point paired with its CPU reference, so every kernel can run on
//! a device, on the host, or in the simulated backend, and the three can be compared.

use std::fmt;

use crate::mem::{MemDesc, ResourceId};

/// An OpenCL C program embedded in the binary and labelled by its file name.
#[derive(Debug)]
pub struct ProgramSource {
    /// File name under `kernels/`, e.g. `march.cl`.
    pub file: &'static str,
    pub text: &'static str,
}

impl ProgramSource {
    /// The source with a `#line` directive, so compiler messages name `file:line`.
    pub fn labelled(&self) -> String {
        format!("#line 1 \"{}\"\n{}", self.file, self.text)
    }
}

/// The CPU reference of a kernel. It receives the same arguments as the OpenCL kernel and must
/// compute the same result; `Err` is reported like a failed kernel launch.
pub type CpuKernelFn = fn(&mut CpuLaunch<'_>) -> Result<(), String>;

pub struct KernelDef {
    pub program: &'static ProgramSource,
    pub entry: &'static str,
    pub cpu: CpuKernelFn,
}

impl fmt::Debug for KernelDef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.program.file, self.entry)
    }
}

impl KernelDef {
    pub fn name(&self) -> &'static str {
        self.entry
    }
}

/// A kernel argument as recorded by a node. Memory arguments say how they are accessed so the
/// scheduler can derive dependencies; nodes never handle events.
#[derive(Clone, Debug, PartialEq)]
pub enum Arg {
    Read(ResourceId),
    Write(ResourceId),
    ReadWrite(ResourceId),
    U32(u32),
    I32(i32),
    F32(f32),
    F32x4([f32; 4]),
    I32x4([i32; 4]),
}

impl Arg {
    pub fn resource(&self) -> Option<ResourceId> {
        match *self {
            Arg::Read(r) | Arg::Write(r) | Arg::ReadWrite(r) => Some(r),
            _ => None,
        }
    }
    pub fn reads(&self) -> bool {
        matches!(self, Arg::Read(_) | Arg::ReadWrite(_))
    }
    pub fn writes(&self) -> bool {
        matches!(self, Arg::Write(_) | Arg::ReadWrite(_))
    }
}

/// Compile-time specialisation, passed to OpenCL as `-D NAME=VALUE` and visible to the CPU
/// reference through [`CpuLaunch::define`].
pub type Defines = Vec<(&'static str, String)>;

pub fn build_options(defines: &[(&'static str, String)]) -> String {
    let mut s = String::from("-cl-std=CL1.2");
    for (k, v) in defines {
        s.push_str(&format!(" -D {k}={v}"));
    }
    s
}

/// A kernel launch with its arguments resolved to host memory, for CPU references.
pub struct CpuLaunch<'a> {
    pub global: [usize; 3],
    defines: &'a [(&'static str, String)],
    args: Vec<CpuArg<'a>>,
    /// Work units the kernel reports (e.g. samples taken); the simulated backend's clock
    /// charges for them.
    pub work: std::sync::atomic::AtomicU64,
}

pub enum CpuArg<'a> {
    Mem {
        desc: MemDesc,
        bytes: Option<&'a mut [u8]>,
    },
    U32(u32),
    I32(i32),
    F32(f32),
    F32x4([f32; 4]),
    I32x4([i32; 4]),
}

impl<'a> CpuLaunch<'a> {
    pub fn new(
        global: [usize; 3],
        defines: &'a [(&'static str, String)],
        args: Vec<CpuArg<'a>>,
    ) -> Self {
        CpuLaunch {
            global,
            defines,
            args,
            work: std::sync::atomic::AtomicU64::new(0),
        }
    }

    /// Reports `n` more units of work (thread-safe).
    pub fn add_work(&self, n: u64) {
        self.work.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
    }

    pub fn define(&self, name: &str) -> Option<&str> {
        self.defines
            .iter()
            .find(|(k, _)| *k == name)
            .map(|(_, v)| v.as_str())
    }

    pub fn define_or(&self, name: &str, default: &str) -> String {
        self.define(name).unwrap_or(default).to_string()
    }

    fn arg(&self, i: usize) -> Result<&CpuArg<'a>, String> {
        self.args
            .get(i)
            .ok_or_else(|| format!("kernel argument {i} missing"))
    }

    pub fn u32(&self, i: usize) -> Result<u32, String> {
        match self.arg(i)? {
            CpuArg::U32(v) => Ok(*v),
            _ => Err(format!("kernel argument {i} is not a uint")),
        }
    }
    pub fn i32(&self, i: usize) -> Result<i32, String> {
        match self.arg(i)? {
            CpuArg::I32(v) => Ok(*v),
            _ => Err(format!("kernel argument {i} is not an int")),
        }
    }
    pub fn f32(&self, i: usize) -> Result<f32, String> {
        match self.arg(i)? {
            CpuArg::F32(v) => Ok(*v),
            _ => Err(format!("kernel argument {i} is not a float")),
        }
    }
    pub fn f32x4(&self, i: usize) -> Result<[f32; 4], String> {
        match self.arg(i)? {
            CpuArg::F32x4(v) => Ok(*v),
            _ => Err(format!("kernel argument {i} is not a float4")),
        }
    }
    pub fn i32x4(&self, i: usize) -> Result<[i32; 4], String> {
        match self.arg(i)? {
            CpuArg::I32x4(v) => Ok(*v),
            _ => Err(format!("kernel argument {i} is not an int4")),
        }
    }
    pub fn desc(&self, i: usize) -> Result<MemDesc, String> {
        match self.arg(i)? {
            CpuArg::Mem { desc, .. } => Ok(*desc),
            _ => Err(format!("kernel argument {i} is not memory")),
        }
    }

    /// Takes memory argument `i` out of the launch, so several can be borrowed at once.
    pub fn take(&mut self, i: usize) -> Result<&'a mut [u8], String> {
        match self.args.get_mut(i) {
            Some(CpuArg::Mem { bytes, .. }) => bytes
                .take()
                .ok_or_else(|| format!("kernel argument {i} taken twice")),
            _ => Err(format!("kernel argument {i} is not memory")),
        }
    }

    pub fn take_f32(&mut self, i: usize) -> Result<&'a mut [f32], String> {
        let b = self.take(i)?;
        bytemuck::try_cast_slice_mut(b).map_err(|e| format!("kernel argument {i}: {e}"))
    }
}
