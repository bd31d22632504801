//! What the engine knows about a device: enough to place work and size memory.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Index of a device in the backend's device list.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct DeviceId(pub usize);

/// Devices that share a context can wait on each other's events and share memory objects;
/// anything that crosses contexts is staged through the host.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct ContextId(pub usize);

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DeviceKind {
    Gpu,
    Cpu,
    Accelerator,
    Other,
}

impl fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DeviceKind::Gpu => "gpu",
            DeviceKind::Cpu => "cpu",
            DeviceKind::Accelerator => "accelerator",
            DeviceKind::Other => "other",
        })
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct DeviceInfo {
    pub id: DeviceId,
    pub context: ContextId,
    pub platform: String,
    pub name: String,
    pub vendor: String,
    pub version: String,
    pub kind: DeviceKind,
    pub compute_units: u32,
    pub clock_mhz: u32,
    pub global_mem_bytes: u64,
    pub max_alloc_bytes: u64,
    pub image_support: bool,
    /// Largest 3D image, (width, height, depth) in texels.
    pub image3d_max: [usize; 3],
    /// Double precision arithmetic is available.
    pub fp64: bool,
    /// In-order compute queues the device gets (at least 1): the backend's default, or in a
    /// plan's devices what the graph's `placement: (compute_queues: N)` asks for. A device's
    /// parts take them in turn, so the kernels of two bricks may run side by side.
    pub compute_queues: u8,
}

impl DeviceInfo {
    /// Short label used in traces, errors and plans: `gpu0`, `cpu1`.
    pub fn label(&self) -> String {
        format!("{}{}", self.kind, self.id.0)
    }

    /// Peak-rate estimate used when nothing better was measured.
    pub fn nominal_rate(&self) -> f64 {
        let per_unit = match self.kind {
            // A GPU compute unit runs many more lanes than a CPU core.
            DeviceKind::Gpu => 64.0,
            DeviceKind::Accelerator => 16.0,
            _ => 4.0,
        };
        (self.compute_units.max(1) as f64) * (self.clock_mhz.max(1) as f64) * per_unit
    }
}

/// Where a command runs: on the host (Rust CPU reference kernels) or on a device queue.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Placement {
    Host,
    Device(DeviceId),
}

impl Placement {
    pub fn device(self) -> Option<DeviceId> {
        match self {
            Placement::Host => None,
            Placement::Device(d) => Some(d),
        }
    }
}

/// The most compute queues a plan gives one device (see
/// [`PlacementSpec::compute_queues`](crate::graph::PlacementSpec::compute_queues)).
pub const MAX_COMPUTE_QUEUES: u8 = 4;

/// Each device has in-order compute queues (`DeviceInfo::compute_queues`, numbered from 0)
/// and an in-order transfer queue, so uploads and downloads overlap with kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Lane {
    Compute(u8),
    Transfer,
}

/// An in-order queue: the host's single lane, or one lane of a device.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Queue {
    Host,
    Device(DeviceId, Lane),
}

impl Queue {
    pub fn placement(self) -> Placement {
        match self {
            Queue::Host => Placement::Host,
            Queue::Device(d, _) => Placement::Device(d),
        }
    }
}
