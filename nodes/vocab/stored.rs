//! Bricks stored on the host where only CPUs render: the pre-filter's element-wise ops (HU->mu
//! and the like) and the march's storage (int16, half, float32) in one parallel pass over the
//! volume, with the occupancy grid and block minima the march would compute on its device.
//!
//! On a CPU device the device's memory is the host's, and its kernels run on the same cores, so
//! the two-step path (upload the float32 brick, convert it in place, quantise it into a second
//! buffer, then read it twice more for the occupancy and the guard's minima) costs four passes
//! over the brick and a float32 copy beside the stored one. Here each voxel is read from the
//! volume twice (once for the block maxima, which give the int16 scale, once to store it) and
//! only the stored brick is uploaded. The values are the device path's to the bit: the same
//! f32 steps in the same order as kernels/filters.cl and march.cl's `quantize`.
//!
//! [`convert_on_host`] rewrites a graph to take this path: its Decompose converts, the
//! pre-filters it absorbed are left empty (and pruned from the plan), and the march reads the
//! stored brick and its grids as uploaded.

use std::sync::Arc;

use drr_engine::{HostBytes, Node};

use super::occupancy::{OCC_SHIFT, blocks};
use super::{DrrNode, PreOp, Storage};
use crate::brick::Brick;
use crate::render::DrrGraph;
use crate::volume::Volume;

/// What a Decompose that converts on the host applies: the absorbed pre-filters' ops, in
/// order, and the march's storage.
#[derive(Clone, Debug, PartialEq)]
pub struct HostConversion {
    pub ops: Vec<PreOp>,
    pub storage: Storage,
}

/// What the march needs besides the stored brick, computed with it on the host (the brick's
/// [`super::Meta`]).
#[derive(Clone, Debug, PartialEq)]
pub struct HostStored {
    /// The int16 scale: the brick's largest |value| (march.cl's qscale).
    pub scale: f32,
    /// Largest |value| of each occupancy block, with its apron (march.cl's `occupancy`).
    pub occupancy: Arc<[f32]>,
    /// Smallest value of each block, with its apron (guard.cl's `block_min`).
    pub block_min: Arc<[f32]>,
}

/// Whether `op` works voxel by voxel (so it can run in the host pass).
fn element_wise(op: &PreOp) -> bool {
    matches!(
        op,
        PreOp::HuToMu { .. }
            | PreOp::GainOffset { .. }
            | PreOp::Threshold { .. }
            | PreOp::Clamp { .. }
    )
}

/// A row of voxels through `ops` in place, one op at a time over the row (loops the compiler
/// vectorises), each as kernels/filters.cl computes it (its CPU mirrors: kernels/filters.rs).
fn apply_row(ops: &[PreOp], row: &mut [f32]) {
    for op in ops {
        match *op {
            PreOp::HuToMu { mu_water_per_mm } => row
                .iter_mut()
                .for_each(|v| *v = 0f32.max(mu_water_per_mm * (1.0 + *v / 1000.0))),
            PreOp::GainOffset { gain, offset } => {
                row.iter_mut().for_each(|v| *v = *v * gain + offset)
            }
            PreOp::Threshold { below } => row
                .iter_mut()
                .for_each(|v| *v = if *v < below { 0.0 } else { *v }),
            PreOp::Clamp { low, high } => row.iter_mut().for_each(|v| *v = v.max(low).min(high)),
            // Not element-wise: never absorbed (see `convert_on_host`).
            _ => {}
        }
    }
}

/// int16 as march.cl's `quantize` stores it: round(v / m * 32767), ties to even, within
/// +-32767. Clamping before rounding is the same (the bounds are integers); adding and taking
/// away 1.5 x 2^23 rounds a float below 2^22 to an integer, ties to even, as `rint` does, in a
/// loop the compiler vectorises (`round_ties_even` is a library call without SSE4.1).
fn quantize_i16(v: f32, m: f32) -> i16 {
    const ROUND: f32 = 12_582_912.0;
    if m > 0.0 {
        let x = (v / m * 32767.0).clamp(-32767.0, 32767.0);
        ((x + ROUND) - ROUND) as i16
    } else {
        0
    }
}

/// Rewrites `graph` so that its Decompose converts and stores the bricks on the host, where
/// the graph is one chain Decompose -> element-wise PreFilters -> RayMarch (each node feeding
/// only the next) that the rewrite has not been applied to. None: the graph stays as it is.
pub fn convert_on_host(graph: &DrrGraph) -> Option<DrrGraph> {
    let mut split = None;
    for (i, n) in graph.nodes() {
        if let DrrNode::Decompose(d) = &n.node {
            if split.is_some() || d.host_conversion.is_some() {
                return None;
            }
            split = Some(i);
        }
    }
    // The one node fed by `i`'s outputs, if exactly one is.
    let only_consumer = |i| {
        let mut found = None;
        for (j, n) in graph.nodes() {
            for port in 0..n.node.inputs().len() {
                if graph.source_of(j, port).is_some_and(|(s, _)| s == i) {
                    if found.is_some() {
                        return None;
                    }
                    found = Some(j);
                }
            }
        }
        found
    };
    let mut at = split?;
    let mut ops = Vec::new();
    let mut filters = Vec::new();
    let march = loop {
        let next = only_consumer(at)?;
        match &graph.node(next).node {
            DrrNode::PreFilter(f) if f.ops.iter().all(element_wise) => {
                ops.extend(f.ops.iter().cloned());
                filters.push(next);
            }
            DrrNode::RayMarch(_) => break next,
            _ => return None,
        }
        at = next;
    };
    let DrrNode::RayMarch(r) = &graph.node(march).node else {
        return None;
    };
    // A material march stores its brick relative to the volume's lowest HU (its own setup).
    if r.materials.is_some() {
        return None;
    }
    let storage = r.storage;
    let mut out = graph.clone();
    for f in filters {
        if let DrrNode::PreFilter(f) = out.node_mut(f) {
            f.ops.clear();
        }
    }
    if let DrrNode::RayMarch(r) = out.node_mut(march) {
        r.host_stored = true;
    }
    if let DrrNode::Decompose(d) = out.node_mut(split?) {
        d.host_conversion = Some(HostConversion { ops, storage });
    }
    Some(out)
}

/// Bytes of a stored brick, for an upload.
enum Stored {
    F32(crate::volume::Voxels),
    Bits16(Vec<u16>),
}

impl AsRef<[u8]> for Stored {
    fn as_ref(&self) -> &[u8] {
        match self {
            Stored::F32(v) => bytemuck::cast_slice(v.as_slice()),
            Stored::Bits16(v) => bytemuck::cast_slice(v),
        }
    }
}

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Brick `brick` of `volume` through `conv`: the bytes to upload and what the march needs.
pub fn store_brick(
    volume: &Volume,
    brick: &Brick,
    conv: &HostConversion,
) -> (HostBytes, HostStored) {
    let d = brick.stored_dims();
    let [nx, ny, _] = volume.dims;
    let st = brick.stored_start;
    let ops = &conv.ops[..];
    let data = volume.data.as_slice();
    // Stored row (y, z) of the brick through the ops.
    let row = |y: usize, z: usize, out: &mut [f32]| {
        let at = ((st[2] + z) * ny + st[1] + y) * nx + st[0];
        out.copy_from_slice(&data[at..at + d[0]]);
        apply_row(ops, out);
    };
    let (occupancy, block_min) = block_grids(d, row);
    let scale = occupancy.iter().fold(0f32, |m, &v| m.max(v));
    let whole = brick.stored_voxels() == data.len();
    let stored = match conv.storage {
        Storage::F32 if ops.is_empty() && whole => Stored::F32(volume.data.clone()),
        Storage::F32 => {
            let mut out = vec![0f32; brick.stored_voxels()];
            rows_in_parallel(&mut out, d, |y, z, dst, _| row(y, z, dst));
            Stored::F32(out.into())
        }
        Storage::I16 | Storage::F16 => {
            let half = conv.storage == Storage::F16;
            let mut out = vec![0u16; brick.stored_voxels()];
            rows_in_parallel(&mut out, d, |y, z, dst, values| {
                row(y, z, values);
                for (o, &v) in dst.iter_mut().zip(values.iter()) {
                    *o = if half {
                        half::f16::from_f32(v).to_bits()
                    } else {
                        quantize_i16(v, scale) as u16
                    };
                }
            });
            Stored::Bits16(out)
        }
    };
    (
        HostBytes::new(Arc::new(stored)),
        HostStored {
            scale,
            occupancy: occupancy.into(),
            block_min: block_min.into(),
        },
    )
}

/// Fills `out` (a brick of dims `d`, x fastest) row by row on every core: `fill(y, z, row,
/// values)`, with a row of floats to work in.
fn rows_in_parallel<T: Send>(
    out: &mut [T],
    d: [usize; 3],
    fill: impl Fn(usize, usize, &mut [T], &mut [f32]) + Sync,
) {
    let slice = d[0] * d[1];
    let per = d[2].div_ceil(threads()).max(1);
    std::thread::scope(|s| {
        for (k, chunk) in out.chunks_mut(per * slice).enumerate() {
            let fill = &fill;
            s.spawn(move || {
                let mut values = vec![0f32; d[0]];
                for (j, row) in chunk.chunks_mut(d[0]).enumerate() {
                    fill(j % d[1], k * per + j / d[1], row, &mut values);
                }
            });
        }
    });
}

/// The occupancy grid (largest |value|) and block minima of a brick of dims `d` whose row
/// (y, z) `row(y, z, out)` writes: block b covers voxels b 2^OCC_SHIFT to (b + 1) 2^OCC_SHIFT
/// inclusive on each axis (the apron interpolation reads), as march.cl's `occupancy` and
/// guard.cl's `block_min` read them. Slabs of blocks along z on every core; in a slab, the rows
/// of each row of blocks fold voxel by voxel (vectorised) before the blocks fold along x.
fn block_grids(
    d: [usize; 3],
    row: impl Fn(usize, usize, &mut [f32]) + Sync,
) -> (Vec<f32>, Vec<f32>) {
    let nb = blocks(d);
    let s = 1usize << OCC_SHIFT;
    let plane = nb[0] * nb[1];
    let mut occ = vec![0f32; plane * nb[2]];
    let mut mins = vec![f32::INFINITY; plane * nb[2]];
    let per = nb[2].div_ceil(threads()).max(1);
    std::thread::scope(|sc| {
        for (k, (occ, mins)) in occ
            .chunks_mut(per * plane)
            .zip(mins.chunks_mut(per * plane))
            .enumerate()
        {
            let row = &row;
            sc.spawn(move || {
                let mut values = vec![0f32; d[0]];
                // Per row of blocks (by): the largest |value| and the smallest value of each x.
                let mut hi = vec![0f32; nb[1] * d[0]];
                let mut lo = vec![f32::INFINITY; nb[1] * d[0]];
                let planes = occ.chunks_mut(plane).zip(mins.chunks_mut(plane));
                for (j, (occ, mins)) in planes.enumerate() {
                    let bz = k * per + j;
                    hi.fill(0.0);
                    lo.fill(f32::INFINITY);
                    for z in bz * s..(bz * s + s + 1).min(d[2]) {
                        for y in 0..d[1] {
                            row(y, z, &mut values);
                            let by = y >> OCC_SHIFT;
                            // A row on a block's low face is also the apron of the block below.
                            let below = (y % s == 0 && y > 0).then(|| by - 1);
                            for b in std::iter::once(by).chain(below) {
                                let h = &mut hi[b * d[0]..(b + 1) * d[0]];
                                let l = &mut lo[b * d[0]..(b + 1) * d[0]];
                                for ((h, l), &v) in h.iter_mut().zip(l.iter_mut()).zip(&values) {
                                    *h = h.max(v.abs());
                                    *l = l.min(v);
                                }
                            }
                        }
                    }
                    for by in 0..nb[1] {
                        let h = &hi[by * d[0]..(by + 1) * d[0]];
                        let l = &lo[by * d[0]..(by + 1) * d[0]];
                        for bx in 0..nb[0] {
                            let x = bx * s..(bx * s + s + 1).min(d[0]);
                            let i = by * nb[0] + bx;
                            occ[i] = h[x.clone()].iter().fold(0f32, |m, &v| m.max(v));
                            mins[i] = l[x].iter().fold(f32::INFINITY, |m, &v| m.min(v));
                        }
                    }
                }
            });
        }
    });
    (occ, mins)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels;
    use crate::volume::Units;
    use drr_engine::kernel::{CpuArg, CpuLaunch};
    use drr_engine::{KernelDef, MemDesc};

    /// A volume of HU-like values with air, water, bone and negative outliers.
    fn vol(dims: [usize; 3]) -> Volume {
        let data = (0..dims.iter().product::<usize>())
            .map(|i| match i % 11 {
                0 | 1 => -1000.0,
                2 => -1024.0,
                3 => 1500.0 + (i % 7) as f32,
                _ => -200.0 + ((i * 37) % 400) as f32 * 1.37,
            })
            .collect();
        Volume::new(
            dims,
            [1.0; 3],
            [0.0; 3],
            Volume::identity_direction(),
            Units::Hounsfield,
            data,
        )
        .unwrap()
    }

    fn mem(bytes: &mut [u8]) -> CpuArg<'_> {
        CpuArg::Mem {
            desc: MemDesc::Buffer { bytes: bytes.len() },
            bytes: Some(bytes),
        }
    }

    fn run(k: &KernelDef, defines: &[(&'static str, String)], args: Vec<CpuArg<'_>>) {
        (k.cpu)(&mut CpuLaunch::new([1, 1, 1], defines, args)).unwrap();
    }

    /// The device's two-step path through its kernels' CPU mirrors: each op in place over the
    /// float brick, then occupancy, block minima, the scale and the storage.
    fn two_step(v: &Volume, b: &Brick, conv: &HostConversion) -> (Vec<u8>, HostStored) {
        let mut x = b.extract(v);
        let n = x.len() as u32;
        for op in &conv.ops {
            let (k, params) = match *op {
                PreOp::HuToMu { mu_water_per_mm } => {
                    (&kernels::HU_TO_MU, vec![CpuArg::F32(mu_water_per_mm)])
                }
                PreOp::GainOffset { gain, offset } => (
                    &kernels::GAIN_OFFSET,
                    vec![CpuArg::F32(gain), CpuArg::F32(offset)],
                ),
                PreOp::Threshold { below } => (&kernels::THRESHOLD, vec![CpuArg::F32(below)]),
                PreOp::Clamp { low, high } => (
                    &kernels::CLAMP_RANGE,
                    vec![CpuArg::F32(low), CpuArg::F32(high)],
                ),
                _ => unreachable!("not element-wise"),
            };
            let mut args = vec![mem(bytemuck::cast_slice_mut(&mut x)), CpuArg::U32(n)];
            args.extend(params);
            run(k, &[], args);
        }
        let d = b.stored_dims();
        let nb = blocks(d);
        let dims = [d[0] as i32, d[1] as i32, d[2] as i32, 0];
        let bl = [nb[0] as i32, nb[1] as i32, nb[2] as i32, OCC_SHIFT as i32];
        let mut occ = vec![0f32; nb.iter().product()];
        let mut mins = occ.clone();
        // The occupancy of a plain march takes no material base HU away (offset 0).
        for (k, out, offset) in [
            (&kernels::OCCUPANCY, &mut occ, Some(0.0)),
            (&kernels::BLOCK_MIN, &mut mins, None),
        ] {
            let mut args = vec![
                mem(bytemuck::cast_slice_mut(&mut x)),
                CpuArg::I32x4(dims),
                mem(bytemuck::cast_slice_mut(out)),
                CpuArg::I32x4(bl),
            ];
            args.extend(offset.map(CpuArg::F32));
            run(k, &[], args);
        }
        let (mut q, blocks_n) = ([0f32], occ.len() as u32);
        run(
            &kernels::ABS_MAX,
            &[],
            vec![
                mem(bytemuck::cast_slice_mut(&mut occ)),
                CpuArg::U32(blocks_n),
                mem(bytemuck::cast_slice_mut(&mut q)),
            ],
        );
        let mut stored = vec![0u8; x.len() * conv.storage.bytes()];
        let defines = [("STORAGE", conv.storage.define().to_string())];
        run(
            &kernels::QUANTIZE,
            &defines,
            vec![
                mem(bytemuck::cast_slice_mut(&mut x)),
                mem(&mut stored),
                CpuArg::U32(n),
                mem(bytemuck::cast_slice_mut(&mut q)),
                CpuArg::F32(0.0),
            ],
        );
        (
            stored,
            HostStored {
                scale: q[0],
                occupancy: occ.into(),
                block_min: mins.into(),
            },
        )
    }

    #[test]
    fn the_host_pass_stores_what_the_two_step_path_stores_bit_for_bit() {
        let v = vol([37, 29, 19]);
        let hu = PreOp::HuToMu {
            mu_water_per_mm: 0.0194,
        };
        let chains = [
            vec![],
            vec![hu.clone()],
            vec![
                hu,
                PreOp::GainOffset {
                    gain: -1.5,
                    offset: 0.01,
                },
                PreOp::Threshold { below: -0.02 },
                PreOp::Clamp {
                    low: -0.03,
                    high: 0.05,
                },
            ],
        ];
        // The whole volume, and a brick with a halo inside it.
        let bricks = [
            Brick::new(0, v.dims, [0; 3], v.dims),
            Brick::with_halo(1, v.dims, [9, 3, 8], [30, 20, 19], 2),
        ];
        for ops in &chains {
            for storage in [Storage::F32, Storage::I16, Storage::F16] {
                for b in &bricks {
                    let conv = HostConversion {
                        ops: ops.clone(),
                        storage,
                    };
                    let (bytes, stored) = store_brick(&v, b, &conv);
                    let (want, want_stored) = two_step(&v, b, &conv);
                    let what = format!("{storage:?} {} ops, brick {}", ops.len(), b.index);
                    assert!(bytes.as_slice() == &want[..], "{what}: bricks differ");
                    assert_eq!(stored, want_stored, "{what}");
                    assert!(stored.scale > 0.0, "{what}");
                }
            }
        }
    }
}
