//! `Decompose`: splits the volume into bricks and uploads each to its device once.
//!
//! Bricks are sized by a policy: equal, proportional to each device's rank (load-balanced), to
//! its memory (memory-balanced), or `Auto`: load-balanced, falling back to memory-balanced and
//! then to streaming when the bricks do not fit. A volume larger than all devices together is
//! streamed: each device holds two bricks at a time and uploads, renders and releases its bricks
//! in turn every frame.

use std::sync::Arc;

use drr_engine::node::Split;
use drr_engine::{
    Describe, DescribeCtx, DeviceInfo, DeviceKind, HostBytes, MemDesc, Node, NodeError,
    ParamProblem, Part, Port, RecordCtx, SplitCtx, Stage,
};
use serde::{Deserialize, Serialize};

use super::stored::{HostConversion, store_brick};
use super::{BRICKS_OUT, Drr, Meta, problem};
use crate::brick::{Brick, BrickPart, split_axis_aligned, split_kd};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Axis {
    /// Recursive bisection along the longest axis, which keeps bricks compact.
    #[default]
    Auto,
    X,
    Y,
    Z,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Policy {
    /// Equal bricks on every device.
    Equal,
    /// Bricks proportional to each device's rank (measured rays per second).
    LoadBalanced,
    /// Bricks proportional to each device's memory.
    MemoryBalanced,
    /// Load-balanced; memory-balanced when that does not fit; streamed when nothing fits.
    #[default]
    Auto,
    /// Load-balanced, then re-split from measured render times when devices finish unevenly.
    Dynamic,
}

fn one() -> u32 {
    1
}
fn memory_fraction() -> f32 {
    0.8
}
fn threshold() -> f32 {
    0.1
}
fn three() -> u32 {
    3
}
/// 2^31: see [`Decompose::max_brick_voxels`].
fn max_brick_voxels() -> u64 {
    1 << 31
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Decompose {
    #[serde(default)]
    pub policy: Policy,
    /// Bricks per device (more bricks: smaller tiles and finer culling).
    #[serde(default = "one")]
    pub bricks_per_device: u32,
    #[serde(default)]
    pub axis: Axis,
    /// Share of a device's global memory its bricks may use.
    #[serde(default = "memory_fraction")]
    pub memory_fraction: f32,
    /// Dynamic: re-split when device render times differ by more than this fraction...
    #[serde(default = "threshold")]
    pub rebalance_threshold: f32,
    /// ... for this many frames in a row.
    #[serde(default = "three")]
    pub rebalance_frames: u32,
    /// A device's share goes into more bricks where one would hold more voxels than this.
    /// NVIDIA's OpenCL samples one 3D image of 2^32 texels at 0.6x the rate of two of 2^31
    /// (H200, 2048x2048x1024 int16).
    #[serde(default = "max_brick_voxels")]
    pub max_brick_voxels: u64,
    /// Set by [`super::convert_on_host`] (never in a graph file): the bricks are converted and
    /// stored on the host, as the march stores them.
    #[serde(skip)]
    pub host_conversion: Option<HostConversion>,
}

impl Default for Decompose {
    fn default() -> Self {
        Decompose {
            policy: Policy::default(),
            bricks_per_device: 1,
            axis: Axis::Auto,
            memory_fraction: memory_fraction(),
            rebalance_threshold: threshold(),
            rebalance_frames: three(),
            max_brick_voxels: max_brick_voxels(),
            host_conversion: None,
        }
    }
}

/// Device bytes a stored voxel costs at the peak of setup: the f32 brick, plus its 3D image on
/// devices that sample images (the brick buffer is freed once the image is filled).
pub fn bytes_per_voxel(d: &DeviceInfo) -> u64 {
    if d.kind == DeviceKind::Gpu && d.image_support {
        8
    } else {
        4
    }
}

/// Bytes the bricks may use on a device, and the largest single allocation.
fn budget(d: &DeviceInfo, fraction: f32) -> (u64, u64) {
    (
        (d.global_mem_bytes as f64 * fraction as f64) as u64,
        d.max_alloc_bytes.max(1),
    )
}

/// Why a set of bricks does not fit, if it does not. Every brick also has a tile the size of
/// the detector (`tile_bytes`) on its device.
fn misfit(
    bricks: &[(Brick, usize)],
    devices: &[DeviceInfo],
    fraction: f32,
    tile_bytes: u64,
) -> Option<String> {
    let mut used = vec![0u64; devices.len()];
    for (b, d) in bricks {
        let dev = &devices[*d];
        let (_, max_alloc) = budget(dev, fraction);
        let bytes = b.stored_voxels() as u64 * 4;
        if bytes > max_alloc {
            return Some(format!(
                "brick {} needs {bytes} B in one allocation; {} allows {max_alloc}",
                b.index,
                dev.label()
            ));
        }
        used[*d] += b.stored_voxels() as u64 * bytes_per_voxel(dev) + tile_bytes;
    }
    for (k, dev) in devices.iter().enumerate() {
        let (total, _) = budget(dev, fraction);
        if used[k] > total {
            return Some(format!(
                "{} would hold {} B of bricks; its budget is {total} B",
                dev.label(),
                used[k]
            ));
        }
    }
    None
}

/// Bricks with their device index, streaming slots, and how the layout was chosen.
type Layout = (Vec<(Brick, usize)>, Option<usize>, String);

impl Decompose {
    pub fn rebalances(&self) -> Option<(f32, u32)> {
        (self.policy == Policy::Dynamic)
            .then_some((self.rebalance_threshold, self.rebalance_frames))
    }

    /// Bricks for `weights` (one per brick, in device order), each with its device index.
    fn bricks(
        &self,
        dims: [usize; 3],
        weights: &[(f64, usize)],
        halo: usize,
        align: usize,
    ) -> Result<Vec<(Brick, usize)>, String> {
        let w: Vec<f64> = weights.iter().map(|(w, _)| *w).collect();
        let cores = match self.axis {
            Axis::Auto => split_kd(dims, &w, align)?,
            Axis::X => split_axis_aligned(dims, 0, &w, align)?,
            Axis::Y => split_axis_aligned(dims, 1, &w, align)?,
            Axis::Z => split_axis_aligned(dims, 2, &w, align)?,
        };
        Ok(cores
            .into_iter()
            .zip(weights)
            .enumerate()
            .map(|(i, ((s, e), (_, d)))| (Brick::with_halo(i, dims, s, e, halo), *d))
            .collect())
    }

    /// `per` bricks per device (more where a brick would exceed `max_brick_voxels`), each
    /// device's share proportional to `share`.
    fn layout(
        &self,
        dims: [usize; 3],
        share: &[f64],
        per: usize,
        halo: usize,
        align: usize,
    ) -> Result<Vec<(Brick, usize)>, String> {
        let voxels = dims.iter().map(|&d| d as f64).product::<f64>();
        let total: f64 = share.iter().sum();
        let cap = self.max_brick_voxels.max(1) as f64;
        let weights: Vec<(f64, usize)> = share
            .iter()
            .enumerate()
            .flat_map(|(d, &s)| {
                let mine = if total > 0.0 { voxels * s / total } else { 0.0 };
                let n = per.max((mine / cap).ceil().min(4096.0) as usize);
                std::iter::repeat_n((s / n as f64, d), n)
            })
            .collect();
        self.bricks(dims, &weights, halo, align)
    }

    fn split_bricks(&self, ctx: &SplitCtx<'_, Drr>) -> Result<Layout, String> {
        let sc = ctx.subject;
        let dims = sc.volume.dims;
        let tile_bytes = (sc.detector[0] * sc.detector[1] * 4) as u64;
        let devices = ctx.devices;
        let n = devices.len();
        let (halo, align) = (ctx.halo.max(1), ctx.alignment.max(1));
        let per = self.bricks_per_device.max(1) as usize;
        let ranks: Vec<f64> = (0..n)
            .map(|k| {
                ctx.weights
                    .get(k)
                    .copied()
                    .filter(|w| w.is_finite() && *w > 0.0)
                    .unwrap_or(1.0)
            })
            .collect();
        let memory: Vec<f64> = devices
            .iter()
            .map(|d| (budget(d, self.memory_fraction).0 / bytes_per_voxel(d)) as f64)
            .collect();
        let equal = vec![1.0; n];
        let share = match self.policy {
            Policy::Equal => &equal,
            Policy::MemoryBalanced => &memory,
            Policy::LoadBalanced | Policy::Auto | Policy::Dynamic => &ranks,
        };
        let first = self.layout(dims, share, per, halo, align)?;
        let Some(why) = misfit(&first, devices, self.memory_fraction, tile_bytes) else {
            return Ok((first, None, format!("{:?}", self.policy)));
        };
        if self.policy != Policy::Auto {
            return Err(format!(
                "{:?} bricks do not fit: {why}; use policy Auto to fall back",
                self.policy
            ));
        }
        // Memory-balanced, with more and smaller bricks for allocation limits.
        let mut per_m = per;
        while per_m <= 64 {
            if let Ok(b) = self.layout(dims, &memory, per_m, halo, align) {
                if misfit(&b, devices, self.memory_fraction, tile_bytes).is_none() {
                    return Ok((b, None, format!("memory-balanced ({why})")));
                }
            }
            per_m *= 2;
        }
        // Streamed: equal bricks small enough that every device holds two at a time.
        let slots = 2usize;
        let voxels: u64 = dims.iter().map(|&d| d as u64).product();
        let per_brick_budget = devices
            .iter()
            .map(|d| {
                let (total, max_alloc) = budget(d, self.memory_fraction);
                (total / slots as u64 / bytes_per_voxel(d)).min(max_alloc / 4)
            })
            .min()
            .unwrap_or(0)
            .max(1);
        // Halos add to the stored size; aim at 3/4 of the budget.
        let mut count = (voxels.div_ceil(per_brick_budget * 3 / 4).max(n as u64)) as usize;
        loop {
            // Bricks go to devices in proportion to rank, interleaved so each device streams.
            let total: f64 = ranks.iter().sum();
            let mut owner = Vec::with_capacity(count);
            let mut credit = vec![0.0; n];
            for _ in 0..count {
                for (k, c) in credit.iter_mut().enumerate() {
                    *c += ranks[k] / total;
                }
                let k = (0..n)
                    .max_by(|&a, &b| credit[a].total_cmp(&credit[b]))
                    .expect("devices");
                credit[k] -= 1.0;
                owner.push(k);
            }
            let weights: Vec<(f64, usize)> = owner.iter().map(|&d| (1.0, d)).collect();
            let bricks = self.bricks(dims, &weights, halo, align)?;
            // A device holds `slots` bricks at a time, and a tile for every brick it renders.
            let fits = (0..n).all(|k| {
                let dev = &devices[k];
                let (total, max_alloc) = budget(dev, self.memory_fraction);
                let mine: Vec<&Brick> = bricks
                    .iter()
                    .filter(|(_, d)| *d == k)
                    .map(|(b, _)| b)
                    .collect();
                let largest = mine
                    .iter()
                    .map(|b| b.stored_voxels() as u64)
                    .max()
                    .unwrap_or(0);
                largest * 4 <= max_alloc
                    && largest * bytes_per_voxel(dev) * slots as u64
                        + mine.len() as u64 * tile_bytes
                        <= total
            });
            if fits {
                return Ok((
                    bricks,
                    Some(slots),
                    format!("streamed in {count} bricks ({why})"),
                ));
            }
            // More bricks only add tiles once bricks are small: stop when the tiles alone would
            // not fit.
            let tiles_fit = (0..n).all(|k| {
                (count as u64 / n as u64 + 1) * tile_bytes
                    <= budget(&devices[k], self.memory_fraction).0
            });
            if count > 1 << 16 || !tiles_fit {
                return Err(format!(
                    "the volume does not fit even streamed in {count} bricks, each with a {tile_bytes} B tile \
                     (the device budgets are {:?} B); without streaming: {why}",
                    devices
                        .iter()
                        .map(|d| budget(d, self.memory_fraction).0)
                        .collect::<Vec<_>>()
                ));
            }
            count *= 2;
        }
    }
}

impl Node for Decompose {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "Decompose"
    }
    fn inputs(&self) -> &'static [Port] {
        &[]
    }
    fn outputs(&self) -> &'static [Port] {
        BRICKS_OUT
    }

    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        if self.bricks_per_device == 0 || self.bricks_per_device > 4096 {
            out.push(problem(
                "bricks_per_device",
                format!("{} must be between 1 and 4096", self.bricks_per_device),
            ));
        }
        if !(self.memory_fraction > 0.0 && self.memory_fraction <= 1.0) {
            out.push(problem(
                "memory_fraction",
                format!("{} must be in (0, 1]", self.memory_fraction),
            ));
        }
        if !(self.rebalance_threshold.is_finite() && self.rebalance_threshold > 0.0) {
            out.push(problem(
                "rebalance_threshold",
                format!("{} must be greater than 0", self.rebalance_threshold),
            ));
        }
        if self.rebalance_frames == 0 {
            out.push(problem("rebalance_frames", "must be at least 1"));
        }
        if self.max_brick_voxels == 0 {
            out.push(problem("max_brick_voxels", "must be at least 1"));
        }
        out
    }

    fn split(&self, ctx: &SplitCtx<'_, Drr>) -> Result<Split<Drr>, NodeError> {
        let (bricks, stream_slots, how) = self.split_bricks(ctx).map_err(NodeError::new)?;
        // Anything but the policy's own layout is a fallback the app should hear about.
        let fallback = (how != format!("{:?}", self.policy)).then(|| format!("bricks {how}"));
        let grid = ctx.subject.volume.grid();
        let dims = grid.dims;
        let parts = bricks
            .into_iter()
            .map(|(b, d)| {
                let range = |a: usize| format!("{}..{}", b.core_start[a], b.core_end[a]);
                let summary = format!(
                    "x {} y {} z {} of {}x{}x{} ({how}), {:.1} MiB stored",
                    range(0),
                    range(1),
                    range(2),
                    dims[0],
                    dims[1],
                    dims[2],
                    (b.stored_voxels() * 4) as f64 / (1 << 20) as f64
                );
                Part {
                    device: ctx.devices[d].id,
                    info: BrickPart { brick: b, grid },
                    summary,
                }
            })
            .collect();
        Ok(Split {
            parts,
            stream_slots,
            fallback,
        })
    }

    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        let b = &ctx.part_info()?.brick;
        let (bytes, note) = match &self.host_conversion {
            Some(c) => (
                c.storage.bytes(),
                Some(format!(
                    "stores {:?} converted on the host ({} pre-filter ops)",
                    c.storage,
                    c.ops.len()
                )),
            ),
            None => (4, None),
        };
        Ok(Describe {
            outputs: vec![(
                MemDesc::Buffer {
                    bytes: b.stored_voxels() * bytes,
                },
                Stage::Setup,
            )],
            note,
            ..Describe::default()
        })
    }

    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let sc = ctx.subject();
        let b = &ctx.part_info()?.brick;
        if let Some(c) = &self.host_conversion {
            let (bytes, stored) = store_brick(&sc.volume, b, c);
            let n = bytes.len();
            ctx.upload(ctx.output(0), bytes);
            ctx.set_meta(ctx.output(0), n, Meta::HostStored(stored));
            return Ok(());
        }
        // No copies beyond the brick's own: a brick that stores the whole volume uploads it
        // straight from the volume's memory (gigabytes, for the paper's largest sizes).
        let bytes = if b.stored_voxels() == sc.volume.data.len() {
            HostBytes::new(Arc::new(F32Bytes(sc.volume.data.clone())))
        } else {
            HostBytes::new(Arc::new(F32Bytes(b.extract(&sc.volume).into())))
        };
        ctx.upload(ctx.output(0), bytes);
        Ok(())
    }
}

/// f32 voxels seen as the bytes an upload sends.
struct F32Bytes(crate::volume::Voxels);

impl AsRef<[u8]> for F32Bytes {
    fn as_ref(&self) -> &[u8] {
        bytemuck::cast_slice(self.0.as_slice())
    }
}
