//! What setup learns about a brick's contents, per block of 2^OCC_SHIFT voxels: where it is
//! occupied (rays skip the rest, see [`super::RayMarch`]) and which blocks are solid (the
//! guard's witnesses cross them, see [`super::guard`]).

use serde::Serialize;

use super::storage::Storage;
use crate::brick::{Brick, Model};

/// Occupancy blocks are 2^OCC_SHIFT voxels on a side.
pub const OCC_SHIFT: u32 = 3;

/// What setup learnt about a brick's contents (metadata of its occupancy grid).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Occupancy {
    pub occupied_blocks: usize,
    pub blocks: usize,
    /// The bounding box of the occupied blocks, [lo, hi) in blocks of the stored brick.
    pub occupied_lo: [usize; 3],
    pub occupied_hi: [usize; 3],
    /// Empty blocks add to the rays that cross them (a material march whose base_hu has a
    /// density): the region is not cut to the occupied blocks.
    pub empty_adds: bool,
}

impl Occupancy {
    /// Reads an occupancy grid (blocks > 0 are occupied) of `nb` blocks per axis.
    pub fn of_grid(occ: &[f32], nb: [usize; 3]) -> Occupancy {
        let (mut lo, mut hi) = ([usize::MAX; 3], [0; 3]);
        let mut occupied_blocks = 0;
        for (i, _) in occ.iter().enumerate().filter(|(_, v)| **v > 0.0) {
            let b = [i % nb[0], i / nb[0] % nb[1], i / (nb[0] * nb[1])];
            for a in 0..3 {
                lo[a] = lo[a].min(b[a]);
                hi[a] = hi[a].max(b[a] + 1);
            }
            occupied_blocks += 1;
        }
        if occupied_blocks == 0 {
            lo = [0; 3];
        }
        Occupancy {
            occupied_blocks,
            blocks: occ.len(),
            occupied_lo: lo,
            occupied_hi: hi,
            empty_adds: false,
        }
    }

    pub fn empty(&self) -> bool {
        self.occupied_blocks == 0
    }

    /// The brick's region (global index coordinates, see [`Brick::region`]) cut to where its
    /// occupied blocks are: every sample or cell outside reads zeros, so rays need not go
    /// there, nor their pixels be launched. None when nothing is left.
    pub fn occupied_region(&self, brick: &Brick, model: Model) -> Option<([f32; 3], [f32; 3])> {
        let (mut lo, mut hi) = brick.region(model);
        let nb = blocks(brick.stored_dims());
        // A sample belongs to the block of its lower corner voxel, clamped into the brick (as
        // march.cl looks it up); a cell of the exact walk spans [i - 1/2, i + 1/2).
        let shift = if model == Model::Exact { 0.5 } else { 0.0 };
        for a in 0..3 {
            let start = brick.stored_start[a] as f32 - shift;
            if self.occupied_lo[a] > 0 {
                lo[a] = lo[a].max(start + (self.occupied_lo[a] << OCC_SHIFT) as f32);
            }
            if self.occupied_hi[a] < nb[a] {
                hi[a] = hi[a].min(start + (self.occupied_hi[a] << OCC_SHIFT) as f32);
            }
            if lo[a] >= hi[a] {
                return None;
            }
        }
        Some((lo, hi))
    }
}

pub(crate) fn blocks(dims: [usize; 3]) -> [usize; 3] {
    dims.map(|d| d.div_ceil(1 << OCC_SHIFT))
}

/// What setup found: the blocks every ray that crosses them must see.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Solid {
    /// Block index and the block's smallest voxel value, spread over the brick.
    pub blocks: Vec<([usize; 3], f32)>,
    /// The brick's largest voxel value (with the apron), for the upper bound on its pixels.
    pub max_value: f32,
}

impl Solid {
    /// The solid blocks of a brick from its per-block minima (`block_min` in guard.cl) and
    /// occupancy maxima; None when the brick has a negative (or NaN) voxel, where values along
    /// a ray may cancel. `storage` sets how small a value survives as nonzero.
    pub fn find(
        block_min: &[f32],
        occupancy: &[f32],
        blocks: [usize; 3],
        storage: Storage,
    ) -> Option<Solid> {
        let n: usize = blocks.iter().product();
        let (mins, occ) = (block_min.get(..n)?, occupancy.get(..n)?);
        if mins.iter().any(|v| v.is_nan() || *v < 0.0) {
            return None;
        }
        let largest = occ.iter().copied().fold(0f32, f32::max);
        let floor = storage.smallest_nonzero(largest);
        let solid: Vec<([usize; 3], f32)> = (0..n)
            .filter(|&i| mins[i] > floor && mins[i].is_finite())
            .map(|i| {
                (
                    [
                        i % blocks[0],
                        i / blocks[0] % blocks[1],
                        i / (blocks[0] * blocks[1]),
                    ],
                    mins[i],
                )
            })
            .collect();
        (!solid.is_empty()).then_some(Solid {
            blocks: solid,
            max_value: largest,
        })
    }
}
