//! A simulated backend: CPU reference kernels, a virtual clock and fault injection, so the
//! scheduler, executor, balancing and traces are tested without OpenCL (after CubeCL's dummy
//! server). Commands execute when enqueued — every dependency has been enqueued, hence run,
//! by then — and get virtual start/end times from a cost model scaled by each device's speed.

use std::sync::Arc;

use parking_lot::Mutex;

use super::{Backend, BackendError, DeviceArg, DeviceOp, DeviceTiming};
use crate::device::{ContextId, DeviceId, DeviceInfo, DeviceKind, Lane, MAX_COMPUTE_QUEUES};
use crate::kernel::CpuArg;
use crate::mem::{HostBuf, MemDesc};

/// One simulated device.
#[derive(Clone, Debug)]
pub struct SimDevice {
    pub name: String,
    pub kind: DeviceKind,
    /// Devices with the same context share memory and events.
    pub context: usize,
    pub memory_bytes: u64,
    /// Work items per virtual nanosecond.
    pub items_per_ns: f64,
    /// Bytes per virtual nanosecond for transfers.
    pub bytes_per_ns: f64,
    /// Compute queues; each runs at full speed beside the others (the simulation orders
    /// commands, it does not share a device's units between its queues).
    pub compute_queues: u8,
}

impl SimDevice {
    pub fn gpu(name: &str) -> SimDevice {
        SimDevice {
            name: name.into(),
            kind: DeviceKind::Gpu,
            context: 0,
            memory_bytes: 8 << 30,
            items_per_ns: 10.0,
            bytes_per_ns: 10.0,
            compute_queues: 1,
        }
    }
    pub fn cpu(name: &str) -> SimDevice {
        SimDevice {
            name: name.into(),
            kind: DeviceKind::Cpu,
            context: 1,
            memory_bytes: 16 << 30,
            items_per_ns: 1.0,
            bytes_per_ns: 20.0,
            compute_queues: 1,
        }
    }
    pub fn speed(mut self, items_per_ns: f64) -> SimDevice {
        self.items_per_ns = items_per_ns;
        self
    }
    pub fn context(mut self, c: usize) -> SimDevice {
        self.context = c;
        self
    }
    pub fn queues(mut self, compute_queues: u8) -> SimDevice {
        self.compute_queues = compute_queues.max(1);
        self
    }
    pub fn memory(mut self, bytes: u64) -> SimDevice {
        self.memory_bytes = bytes;
        self
    }
}

/// Faults the simulated backend injects.
#[derive(Clone, Debug, PartialEq)]
pub enum Fault {
    /// Kernel `entry` on `device` fails; `late` makes the failure surface at wait, not enqueue.
    KernelFails {
        device: usize,
        entry: String,
        late: bool,
    },
    /// The device disappears after `after` more commands.
    DeviceLost { device: usize, after: usize },
    /// Kernel `entry` on `device` leaves its outputs untouched (zeros): a silent wrong result.
    KernelSkips { device: usize, entry: String },
    /// Allocations that would take `device` above `limit_bytes` fail, although it reports more
    /// memory: what other applications holding memory look like.
    OutOfMemory { device: usize, limit_bytes: u64 },
}

pub struct SimMem {
    pub desc: MemDesc,
    device: usize,
    data: Mutex<HostBuf>,
    allocated: Arc<Mutex<Vec<u64>>>,
}

impl SimMem {
    /// A copy of the contents, for tests.
    pub fn contents(&self) -> Vec<u8> {
        self.data.lock().bytes().to_vec()
    }
}

impl Drop for SimMem {
    fn drop(&mut self) {
        self.allocated.lock()[self.device] -= self.desc.bytes() as u64;
    }
}

#[derive(Debug)]
pub struct SimEvent {
    timing: DeviceTiming,
    error: Option<BackendError>,
}

struct State {
    /// Virtual time at which each (device, lane) is next free (see `lane_index`).
    clocks: Vec<Vec<u64>>,
    lost: Vec<bool>,
    commands_left: Vec<Option<usize>>,
}

pub struct SimBackend {
    specs: Vec<SimDevice>,
    infos: Vec<DeviceInfo>,
    faults: Mutex<Vec<Fault>>,
    state: Mutex<State>,
    allocated: Arc<Mutex<Vec<u64>>>,
}

impl SimBackend {
    pub fn new(specs: Vec<SimDevice>) -> SimBackend {
        let infos = specs
            .iter()
            .enumerate()
            .map(|(i, s)| DeviceInfo {
                id: DeviceId(i),
                context: ContextId(s.context),
                platform: format!("Simulated platform {}", s.context),
                name: s.name.clone(),
                vendor: "drr".into(),
                version: "sim".into(),
                kind: s.kind,
                compute_units: (s.items_per_ns * 4.0).ceil() as u32,
                clock_mhz: 1000,
                global_mem_bytes: s.memory_bytes,
                max_alloc_bytes: s.memory_bytes / 2,
                image_support: true,
                image3d_max: [2048, 2048, 2048],
                fp64: true,
                compute_queues: s.compute_queues,
            })
            .collect();
        let n = specs.len();
        // A lane for every compute queue a plan may give out (see `MAX_COMPUTE_QUEUES`).
        let clocks = specs
            .iter()
            .map(|s| vec![0; 1 + s.compute_queues.max(MAX_COMPUTE_QUEUES) as usize])
            .collect();
        SimBackend {
            specs,
            infos,
            faults: Mutex::new(Vec::new()),
            state: Mutex::new(State {
                clocks,
                lost: vec![false; n],
                commands_left: vec![None; n],
            }),
            allocated: Arc::new(Mutex::new(vec![0; n])),
        }
    }

    pub fn inject(&self, fault: Fault) {
        if let Fault::DeviceLost { device, after } = fault {
            self.state.lock().commands_left[device] = Some(after);
        }
        self.faults.lock().push(fault);
    }

    pub fn clear_faults(&self) {
        self.faults.lock().clear();
        let mut st = self.state.lock();
        st.commands_left.iter_mut().for_each(|c| *c = None);
        st.lost.iter_mut().for_each(|l| *l = false);
    }

    /// Bytes currently allocated on `device`.
    pub fn allocated_bytes(&self, device: usize) -> u64 {
        self.allocated.lock()[device]
    }

    /// Virtual time at which each device is idle again.
    pub fn clock_ns(&self, device: usize) -> u64 {
        let st = self.state.lock();
        st.clocks[device].iter().copied().max().unwrap_or(0)
    }

    fn label(&self, d: usize) -> String {
        self.infos[d].label()
    }
}

fn lane_index(l: Lane) -> usize {
    match l {
        Lane::Transfer => 0,
        Lane::Compute(k) => 1 + k as usize,
    }
}

impl Backend for SimBackend {
    type Mem = Arc<SimMem>;
    type Event = Arc<SimEvent>;

    fn name(&self) -> &'static str {
        "simulated"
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
        let d = device.0;
        let bytes = desc.bytes() as u64;
        if self.state.lock().lost[d] {
            return Err(BackendError::DeviceLost {
                device: self.label(d),
                detail: "lost before allocation".into(),
            });
        }
        let limit = self.faults.lock().iter().fold(u64::MAX, |m, f| match f {
            Fault::OutOfMemory {
                device,
                limit_bytes,
            } if *device == d => m.min(*limit_bytes),
            _ => m,
        });
        let mut allocated = self.allocated.lock();
        let info = &self.infos[d];
        if bytes > info.max_alloc_bytes || allocated[d] + bytes > info.global_mem_bytes.min(limit) {
            return Err(BackendError::OutOfMemory {
                device: self.label(d),
                detail: format!(
                    "{label}: {bytes} B requested, {} B of {} B in use",
                    allocated[d],
                    info.global_mem_bytes.min(limit)
                ),
            });
        }
        allocated[d] += bytes;
        Ok(Arc::new(SimMem {
            desc: *desc,
            device: d,
            data: Mutex::new(HostBuf::zeroed(desc.bytes())),
            allocated: self.allocated.clone(),
        }))
    }

    unsafe fn enqueue(
        &self,
        device: DeviceId,
        lane: Lane,
        op: DeviceOp<'_, Self::Mem>,
        wait: &[Self::Event],
    ) -> Result<Self::Event, BackendError> {
        let d = device.0;
        {
            let mut st = self.state.lock();
            if let Some(left) = st.commands_left[d] {
                if left == 0 {
                    st.lost[d] = true;
                }
                st.commands_left[d] = Some(left.saturating_sub(1));
            }
            if st.lost[d] {
                return Err(BackendError::DeviceLost {
                    device: self.label(d),
                    detail: "simulated loss".into(),
                });
            }
        }
        let spec = &self.specs[d];
        let mut late_error = None;
        let cost_ns: f64 = match op {
            DeviceOp::Upload { dst, src, len, .. } => {
                let mut g = dst.data.lock();
                let n = len.min(g.len());
                // SAFETY: the caller keeps `src` valid for `len` bytes until completion, and
                // simulated commands complete before enqueue returns.
                let s = unsafe { std::slice::from_raw_parts(src, n) };
                g.bytes_mut()[..n].copy_from_slice(s);
                len as f64 / spec.bytes_per_ns
            }
            DeviceOp::Download { src, dst, len } => {
                let g = src.data.lock();
                let n = len.min(g.len());
                // SAFETY: as above, for `dst`.
                unsafe { std::ptr::copy_nonoverlapping(g.bytes().as_ptr(), dst, n) };
                len as f64 / spec.bytes_per_ns
            }
            DeviceOp::Copy {
                src, dst, bytes, ..
            } => {
                if Arc::ptr_eq(src, dst) {
                    return Err(BackendError::Other("copy onto itself".into()));
                }
                let s = src.data.lock();
                let mut t = dst.data.lock();
                let n = bytes.min(s.len()).min(t.len());
                t.bytes_mut()[..n].copy_from_slice(&s.bytes()[..n]);
                bytes as f64 / spec.bytes_per_ns
            }
            DeviceOp::Launch {
                kernel,
                defines,
                args,
                global,
                local,
            } => {
                let faults = self.faults.lock().clone();
                for f in &faults {
                    match f {
                        Fault::KernelFails {
                            device,
                            entry,
                            late,
                        } if *device == d && super::fault_names_entry(entry, kernel.entry) => {
                            let e = BackendError::Other(format!(
                                "simulated failure of kernel {entry} on {}",
                                self.label(d)
                            ));
                            if *late {
                                late_error = Some(e);
                            } else {
                                return Err(e);
                            }
                        }
                        _ => {}
                    }
                }
                let skip = faults.iter().any(
                    |f| matches!(f, Fault::KernelSkips { device, entry } if *device == d && super::fault_names_entry(entry, kernel.entry)),
                );
                let items: usize = global.iter().product();
                let mut work = 0u64;
                if !skip && late_error.is_none() {
                    // Lock each distinct buffer once, in argument order.
                    let mut mems: Vec<&Arc<SimMem>> = Vec::new();
                    for a in &args {
                        if let DeviceArg::Mem(m, _) = a {
                            if mems.iter().any(|x| Arc::ptr_eq(x, m)) {
                                return Err(BackendError::Other(format!(
                                    "{}: the same buffer is passed twice",
                                    kernel.entry
                                )));
                            }
                            if m.device != d && self.specs[m.device].context != spec.context {
                                return Err(BackendError::Other(format!(
                                    "{}: buffer from another context",
                                    kernel.entry
                                )));
                            }
                            mems.push(m);
                        }
                    }
                    let mut guards: Vec<_> = mems.iter().map(|m| m.data.lock()).collect();
                    let mut slices: Vec<Option<&mut [u8]>> =
                        guards.iter_mut().map(|g| Some(g.bytes_mut())).collect();
                    let mut k = 0;
                    let cpu_args = args
                        .iter()
                        .map(|a| match a {
                            DeviceArg::Mem(_, desc) => {
                                k += 1;
                                CpuArg::Mem {
                                    desc: *desc,
                                    bytes: slices[k - 1].take(),
                                }
                            }
                            DeviceArg::U32(v) => CpuArg::U32(*v),
                            DeviceArg::I32(v) => CpuArg::I32(*v),
                            DeviceArg::F32(v) => CpuArg::F32(*v),
                            DeviceArg::F32x4(v) => CpuArg::F32x4(*v),
                            DeviceArg::I32x4(v) => CpuArg::I32x4(*v),
                        })
                        .collect();
                    let _ = local;
                    work =
                        super::run_cpu_kernel(kernel, defines, global, cpu_args).map_err(|e| {
                            BackendError::Other(format!(
                                "{} on {}: {e}",
                                kernel.entry,
                                self.label(d)
                            ))
                        })?;
                }
                // A kernel costs its work items, or the work it reports when that is more
                // (a ray march: its samples).
                (items as u64).max(work) as f64 / spec.items_per_ns
            }
        };
        let mut st = self.state.lock();
        let ready = wait.iter().map(|e| e.timing.end_ns).max().unwrap_or(0);
        let clocks = &mut st.clocks[d];
        let last = clocks.len() - 1;
        let lane_clock = &mut clocks[lane_index(lane).min(last)];
        let start = (*lane_clock).max(ready);
        let end = start + cost_ns.max(1.0).round() as u64;
        *lane_clock = end;
        Ok(Arc::new(SimEvent {
            timing: DeviceTiming {
                queued_ns: start,
                submit_ns: start,
                start_ns: start,
                end_ns: end,
            },
            error: late_error,
        }))
    }

    fn flush(&self, _device: DeviceId, _lane: Lane) -> Result<(), BackendError> {
        Ok(())
    }

    fn wait(&self, events: &[Self::Event]) -> Result<(), BackendError> {
        match events.iter().find_map(|e| e.error.clone()) {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn timing(&self, event: &Self::Event) -> Option<DeviceTiming> {
        Some(event.timing)
    }
}
