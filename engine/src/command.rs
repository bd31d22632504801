//! Commands: what nodes record. A command names the resources it reads and writes; the
//! scheduler turns those into waits. Nodes never see events.

use std::sync::Arc;

use serde::Serialize;

use crate::device::Placement;
use crate::kernel::{Arg, Defines, KernelDef};
use crate::mem::ResourceId;

/// Bytes the host hands to a device, shared so a large volume is not copied per brick.
#[derive(Clone)]
pub struct HostBytes {
    data: Arc<dyn AsRef<[u8]> + Send + Sync>,
    offset: usize,
    len: usize,
}

impl HostBytes {
    pub fn new(data: Arc<dyn AsRef<[u8]> + Send + Sync>) -> HostBytes {
        let len = (*data).as_ref().len();
        HostBytes {
            data,
            offset: 0,
            len,
        }
    }
    pub fn from_vec(v: Vec<u8>) -> HostBytes {
        HostBytes::new(Arc::new(v))
    }
    pub fn as_slice(&self) -> &[u8] {
        &(*self.data).as_ref()[self.offset..self.offset + self.len]
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl std::fmt::Debug for HostBytes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "HostBytes({} bytes)", self.len)
    }
}

#[derive(Clone, Debug)]
pub struct Launch {
    pub kernel: &'static KernelDef,
    pub defines: Defines,
    pub args: Vec<Arg>,
    pub global: [usize; 3],
    /// Work-group size; the global size is rounded up to a multiple of it, so kernels check
    /// their bounds.
    pub local: Option<[usize; 3]>,
}

#[derive(Clone, Debug)]
pub enum Op {
    /// Host bytes into a resource (an upload when the resource is on a device).
    Upload {
        dst: ResourceId,
        data: HostBytes,
    },
    /// The first `bytes` of `src` into `dst`. Direction follows placements: device to host is a
    /// download, host to device an upload, device to device (same context) a device copy, and a
    /// buffer copied into a 3D image fills the image.
    Copy {
        src: ResourceId,
        dst: ResourceId,
        bytes: usize,
    },
    Launch(Launch),
}

/// What a node records, before scheduling.
#[derive(Clone, Debug)]
pub struct Command {
    /// Node instance label, e.g. `march[2]`; transfers are `stage[...]`.
    pub label: String,
    /// Index of the plan instance that recorded this command.
    pub instance: usize,
    pub placement: Placement,
    /// Which of its device's compute queues a kernel or device copy runs on (the instance's
    /// `compute_lane`); transfers between host and device ignore it.
    pub lane: u8,
    pub op: Op,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Access {
    Read,
    Write,
    ReadWrite,
}

impl Command {
    /// Every resource the command touches and how.
    pub fn accesses(&self) -> Vec<(ResourceId, Access)> {
        match &self.op {
            Op::Upload { dst, .. } => vec![(*dst, Access::Write)],
            Op::Copy { src, dst, .. } => vec![(*src, Access::Read), (*dst, Access::Write)],
            Op::Launch(l) => l
                .args
                .iter()
                .filter_map(|a| {
                    let r = a.resource()?;
                    Some((
                        r,
                        match (a.reads(), a.writes()) {
                            (true, true) => Access::ReadWrite,
                            (true, false) => Access::Read,
                            _ => Access::Write,
                        },
                    ))
                })
                .collect(),
        }
    }

    /// The same command on other resources (`f` maps each one it touches).
    pub fn map_resources(&mut self, f: &dyn Fn(ResourceId) -> ResourceId) {
        match &mut self.op {
            Op::Upload { dst, .. } => *dst = f(*dst),
            Op::Copy { src, dst, .. } => {
                *src = f(*src);
                *dst = f(*dst);
            }
            Op::Launch(l) => {
                for a in &mut l.args {
                    if let Arg::Read(r) | Arg::Write(r) | Arg::ReadWrite(r) = a {
                        *r = f(*r);
                    }
                }
            }
        }
    }

    /// Short description for traces: kernel name or transfer kind.
    pub fn what(&self) -> String {
        match &self.op {
            Op::Upload { data, .. } => format!("upload {} B", data.len()),
            Op::Copy { bytes, .. } => format!("copy {bytes} B"),
            Op::Launch(l) => l.kernel.entry.to_string(),
        }
    }

    pub fn bytes_moved(&self) -> usize {
        match &self.op {
            Op::Upload { data, .. } => data.len(),
            Op::Copy { bytes, .. } => *bytes,
            Op::Launch(_) => 0,
        }
    }
}
