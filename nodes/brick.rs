//! Bricks: the parts a volume is split into. A brick owns the voxels of its core; it stores one
//! more voxel on each side where a neighbour exists (the halo trilinear sampling needs), so
//! samples near a seam read the same voxels as in the unsplit volume.

use serde::{Deserialize, Serialize};

use crate::volume::Volume;

/// How a ray reads the volume between voxel centres.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Model {
    /// The value of the nearest voxel, sampled at a fixed step.
    Nearest,
    /// Trilinear interpolation, sampled at a fixed step.
    Trilinear,
    /// Piecewise-constant voxels, each occupying its whole cell: the radiological path
    /// (Siddon/Jacobs), exact up to float rounding.
    Exact,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Brick {
    pub index: usize,
    pub volume_dims: [usize; 3],
    /// Voxels this brick owns: [core_start, core_end) per axis.
    pub core_start: [usize; 3],
    pub core_end: [usize; 3],
    /// Voxels it stores (core plus halo, clipped to the volume).
    pub stored_start: [usize; 3],
    pub stored_end: [usize; 3],
}

impl Brick {
    pub fn new(
        index: usize,
        volume_dims: [usize; 3],
        core_start: [usize; 3],
        core_end: [usize; 3],
    ) -> Brick {
        Brick::with_halo(index, volume_dims, core_start, core_end, 1)
    }

    /// A brick storing `halo` voxels beyond its core on each side (at least the one voxel
    /// trilinear sampling needs).
    pub fn with_halo(
        index: usize,
        volume_dims: [usize; 3],
        core_start: [usize; 3],
        core_end: [usize; 3],
        halo: usize,
    ) -> Brick {
        let halo = halo.max(1);
        let mut stored_start = core_start;
        let mut stored_end = core_end;
        for a in 0..3 {
            stored_start[a] = core_start[a].saturating_sub(halo);
            stored_end[a] = (core_end[a] + halo).min(volume_dims[a]);
        }
        Brick {
            index,
            volume_dims,
            core_start,
            core_end,
            stored_start,
            stored_end,
        }
    }

    pub fn stored_dims(&self) -> [usize; 3] {
        [0, 1, 2].map(|a| self.stored_end[a] - self.stored_start[a])
    }

    pub fn stored_voxels(&self) -> usize {
        self.stored_dims().iter().product()
    }

    pub fn core_voxels(&self) -> usize {
        (0..3)
            .map(|a| self.core_end[a] - self.core_start[a])
            .product()
    }

    /// The part of space this brick integrates, in global index coordinates: voxel cells
    /// [i - 1/2, i + 1/2) of its core; at the volume's outer faces, the whole support of the
    /// model (trilinear interpolation fades to zero over one more voxel).
    pub fn region(&self, model: Model) -> ([f32; 3], [f32; 3]) {
        let outer = match model {
            Model::Trilinear => 1.0,
            Model::Nearest | Model::Exact => 0.5,
        };
        let mut lo = [0f32; 3];
        let mut hi = [0f32; 3];
        for a in 0..3 {
            lo[a] = if self.core_start[a] == 0 {
                -outer
            } else {
                self.core_start[a] as f32 - 0.5
            };
            hi[a] = if self.core_end[a] == self.volume_dims[a] {
                (self.volume_dims[a] as f32 - 1.0) + outer
            } else {
                self.core_end[a] as f32 - 0.5
            };
        }
        (lo, hi)
    }

    /// The brick on the grid `factor` times coarser (see [`crate::volume::Grid::coarsened`]):
    /// coarse voxel J covers fine voxels [factor J, factor J + factor). The core must be cut
    /// on multiples of `factor` (or end at the volume's end). The stored range keeps only the
    /// coarse voxels whose fine voxels are all stored or lie outside the volume, so each can be
    /// averaged exactly.
    pub fn coarsened(&self, factor: usize) -> Brick {
        let f = factor.max(1);
        let dims = self.volume_dims;
        let mut b = Brick {
            index: self.index,
            volume_dims: dims.map(|d| d.div_ceil(f)),
            core_start: self.core_start.map(|s| s / f),
            core_end: self.core_end.map(|e| e.div_ceil(f)),
            stored_start: self.stored_start.map(|s| s.div_ceil(f)),
            stored_end: self.stored_end,
        };
        for (a, end) in b.stored_end.iter_mut().enumerate() {
            *end = if self.stored_end[a] >= dims[a] {
                b.volume_dims[a]
            } else {
                self.stored_end[a] / f
            };
        }
        b
    }

    /// Whether the core starts and ends on multiples of `factor` (or at the volume's end).
    pub fn aligned_to(&self, factor: usize) -> bool {
        let f = factor.max(1);
        (0..3).all(|a| {
            self.core_start[a] % f == 0
                && (self.core_end[a] % f == 0 || self.core_end[a] == self.volume_dims[a])
        })
    }

    /// Whether the brick stores `halo` voxels beyond its core on every side (or up to the
    /// volume's faces).
    pub fn stores_halo(&self, halo: usize) -> bool {
        (0..3).all(|a| {
            self.stored_start[a] <= self.core_start[a].saturating_sub(halo)
                && self.stored_end[a] >= (self.core_end[a] + halo).min(self.volume_dims[a])
        })
    }

    /// Copies the stored voxels out of the volume (x fastest), slices spread over the cores:
    /// bricks of the paper's largest volume are gigabytes each, and one thread copying them
    /// (and faulting in their pages) made setup take four times as long as a whole volume.
    pub fn extract(&self, volume: &Volume) -> Vec<f32> {
        let [nx, ny, _] = volume.dims;
        let d = self.stored_dims();
        let slice = d[0] * d[1];
        let mut out: Vec<f32> = Vec::with_capacity(self.stored_voxels());
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let per = d[2].div_ceil(threads).max(1);
        std::thread::scope(|s| {
            let chunks = out.spare_capacity_mut()[..d[2] * slice].chunks_mut(per * slice);
            for (k, chunk) in chunks.enumerate() {
                s.spawn(move || {
                    for (j, dst) in chunk.chunks_mut(d[0]).enumerate() {
                        let (z, y) = (k * per + j / d[1], j % d[1]);
                        let row = ((self.stored_start[2] + z) * ny + self.stored_start[1] + y) * nx
                            + self.stored_start[0];
                        for (o, v) in dst.iter_mut().zip(&volume.data[row..row + d[0]]) {
                            o.write(*v);
                        }
                    }
                });
            }
        });
        // SAFETY: the chunks cover the first stored_voxels() elements, each written above.
        unsafe { out.set_len(d[2] * slice) };
        out
    }
}

/// Splits `dims` into `n` bricks along `axis` with sizes proportional to `weights` (equal when
/// all weights are equal). Each brick gets at least one slice.
pub fn split_axis(dims: [usize; 3], axis: usize, weights: &[f64]) -> Result<Vec<Brick>, String> {
    Ok(split_axis_aligned(dims, axis, weights, 1)?
        .into_iter()
        .enumerate()
        .map(|(i, (s, e))| Brick::new(i, dims, s, e))
        .collect())
}

/// A brick's core: [start, end) voxels per axis.
pub type Core = ([usize; 3], [usize; 3]);

/// Cores (start, end) of slabs along `axis` sized by `weights`, cut on multiples of `align`.
pub fn split_axis_aligned(
    dims: [usize; 3],
    axis: usize,
    weights: &[f64],
    align: usize,
) -> Result<Vec<Core>, String> {
    let align = align.max(1);
    let n = weights.len();
    let len = dims[axis];
    if n == 0 {
        return Err("no bricks requested".into());
    }
    let slots = len.div_ceil(align);
    if n > slots {
        return Err(format!(
            "cannot split {len} slices along axis {axis} into {n} bricks (cuts every {align})"
        ));
    }
    let total: f64 = weights.iter().sum();
    let valid = |w: f64| w.is_finite() && w >= 0.0;
    if !valid(total) || total == 0.0 || weights.iter().any(|&w| !valid(w)) {
        return Err(format!(
            "brick weights {weights:?} must be non-negative with a positive sum"
        ));
    }
    // Cumulative rounding (in units of `align`) so sizes add up exactly; then make every brick
    // non-empty.
    let mut cuts = vec![0usize];
    let mut acc = 0.0;
    for w in weights {
        acc += w;
        cuts.push(((acc / total) * slots as f64).round() as usize);
    }
    *cuts.last_mut().expect("n >= 1") = slots;
    for i in 1..=n {
        cuts[i] = cuts[i].max(cuts[i - 1] + 1).min(slots - (n - i));
    }
    Ok((0..n)
        .map(|i| {
            let mut s = [0, 0, 0];
            let mut e = dims;
            s[axis] = cuts[i] * align;
            e[axis] = (cuts[i + 1] * align).min(len);
            (s, e)
        })
        .collect())
}

/// Cores (start, end) from recursive bisection (a k-d tree): the weights are split into two
/// groups of about equal sum, keeping their order, and the box is cut along its longest axis
/// in that ratio, at a multiple of `alignment`. Leaves come back in weight order, so the
/// bricks of one device (consecutive weights) are neighbours.
pub fn split_kd(dims: [usize; 3], weights: &[f64], alignment: usize) -> Result<Vec<Core>, String> {
    let valid = |w: f64| w.is_finite() && w > 0.0;
    if weights.is_empty() || weights.iter().any(|&w| !valid(w)) {
        return Err(format!("brick weights {weights:?} must be positive"));
    }
    let mut out = Vec::with_capacity(weights.len());
    kd(([0; 3], dims), weights, alignment.max(1), dims, &mut out)?;
    Ok(out)
}

fn kd(
    (lo, hi): ([usize; 3], [usize; 3]),
    weights: &[f64],
    align: usize,
    dims: [usize; 3],
    out: &mut Vec<Core>,
) -> Result<(), String> {
    if weights.len() == 1 {
        out.push((lo, hi));
        return Ok(());
    }
    let total: f64 = weights.iter().sum();
    // The split of the weight list closest to half the total.
    let mut acc = 0.0;
    let mut k = 1;
    let mut best = f64::INFINITY;
    for (i, w) in weights[..weights.len() - 1].iter().enumerate() {
        acc += w;
        if (acc - total / 2.0).abs() < best {
            best = (acc - total / 2.0).abs();
            k = i + 1;
        }
    }
    let frac = weights[..k].iter().sum::<f64>() / total;
    // Longest axis that can still be cut on the alignment grid.
    let cuttable = |a: usize| {
        let first = lo[a].div_ceil(align) * align;
        first + align <= hi[a] || (hi[a] == dims[a] && first < hi[a] && first > lo[a])
    };
    let axis = (0..3)
        .filter(|&a| hi[a] - lo[a] >= 2 && cuttable(a))
        .max_by_key(|&a| (hi[a] - lo[a], a))
        .ok_or_else(|| {
            format!(
                "cannot split a {:?} brick into {} parts",
                [0, 1, 2].map(|a| hi[a] - lo[a]),
                weights.len()
            )
        })?;
    let len = (hi[axis] - lo[axis]) as f64;
    let want = lo[axis] as f64 + frac * len;
    // Nearest aligned cut strictly inside the box.
    let mut cut = ((want / align as f64).round() as usize) * align;
    let min_cut = (lo[axis] + 1).div_ceil(align) * align;
    let max_cut = ((hi[axis] - 1) / align) * align;
    if min_cut > max_cut {
        return Err(format!(
            "cannot cut a brick of {} voxels on a {align}-voxel grid",
            hi[axis] - lo[axis]
        ));
    }
    cut = cut.clamp(min_cut, max_cut);
    let (mut left_hi, mut right_lo) = (hi, lo);
    left_hi[axis] = cut;
    right_lo[axis] = cut;
    kd((lo, left_hi), &weights[..k], align, dims, out)?;
    kd((right_lo, hi), &weights[k..], align, dims, out)
}

/// The axis along which a volume's bricks stay most compact: the longest.
pub fn longest_axis(dims: [usize; 3]) -> usize {
    (0..3).max_by_key(|&a| (dims[a], a)).expect("three axes")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_cover_the_volume_once() {
        for n in 1..=9 {
            let bricks = split_axis([64, 40, 7], 0, &vec![1.0; n]).unwrap();
            let mut covered = vec![0; 64];
            for b in &bricks {
                covered[b.core_start[0]..b.core_end[0]]
                    .iter_mut()
                    .for_each(|c| *c += 1);
                assert!(b.core_end[0] > b.core_start[0]);
            }
            assert!(covered.iter().all(|&c| c == 1), "n = {n}: {covered:?}");
        }
    }

    #[test]
    fn extract_copies_each_bricks_stored_voxels() {
        let dims = [13, 7, 11];
        let data: Vec<f32> = (0..dims.iter().product::<usize>())
            .map(|i| i as f32)
            .collect();
        let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let units = crate::volume::Units::MuPerMm;
        let v = Volume::new(dims, [1.0; 3], [0.0; 3], identity, units, data).unwrap();
        for axis in 0..3 {
            for b in split_axis(dims, axis, &[1.0, 2.0, 1.0]).unwrap() {
                let got = b.extract(&v);
                let mut want = Vec::new();
                for z in b.stored_start[2]..b.stored_end[2] {
                    for y in b.stored_start[1]..b.stored_end[1] {
                        for x in b.stored_start[0]..b.stored_end[0] {
                            want.push(v.data[(z * dims[1] + y) * dims[0] + x]);
                        }
                    }
                }
                assert_eq!(got, want, "axis {axis}, brick {}", b.index);
            }
        }
    }

    #[test]
    fn weighted_split_follows_weights() {
        let b = split_axis([100, 1, 1], 0, &[3.0, 1.0]).unwrap();
        assert_eq!((b[0].core_end[0], b[1].core_end[0]), (75, 100));
    }

    #[test]
    fn halo_is_one_voxel_where_a_neighbour_exists() {
        let b = split_axis([10, 4, 4], 0, &[1.0, 1.0]).unwrap();
        assert_eq!((b[0].stored_start[0], b[0].stored_end[0]), (0, 6));
        assert_eq!((b[1].stored_start[0], b[1].stored_end[0]), (4, 10));
        let (lo, hi) = b[0].region(Model::Trilinear);
        assert_eq!((lo[0], hi[0], lo[1], hi[1]), (-1.0, 4.5, -1.0, 4.0));
    }

    #[test]
    fn coarsened_bricks_tile_the_coarse_grid() {
        // 11 voxels cut at 6 with a 2-voxel halo, coarsened by 2: cores 0..3 and 3..6 of 6.
        let a = Brick::with_halo(0, [11, 4, 4], [0, 0, 0], [6, 4, 4], 2).coarsened(2);
        let b = Brick::with_halo(1, [11, 4, 4], [6, 0, 0], [11, 4, 4], 2).coarsened(2);
        assert_eq!(
            (
                a.core_start[0],
                a.core_end[0],
                b.core_start[0],
                b.core_end[0]
            ),
            (0, 3, 3, 6)
        );
        assert_eq!((a.stored_start[0], a.stored_end[0]), (0, 4));
        assert_eq!((b.stored_start[0], b.stored_end[0]), (2, 6));
        assert_eq!(a.volume_dims, [6, 2, 2]);
        // A halo of 3 fine voxels ends inside a coarse voxel: that one is not stored.
        let c = Brick::with_halo(1, [12, 4, 4], [6, 0, 0], [12, 4, 4], 3).coarsened(2);
        assert_eq!((c.stored_start[0], c.stored_end[0]), (2, 6));
        assert!(Brick::with_halo(0, [11, 4, 4], [0, 0, 0], [6, 4, 4], 2).stores_halo(2));
        assert!(!Brick::with_halo(0, [11, 4, 4], [0, 0, 0], [6, 4, 4], 2).stores_halo(3));
    }

    #[test]
    fn too_many_bricks_is_an_error() {
        assert!(split_axis([3, 5, 5], 0, &[1.0; 4]).is_err());
    }
}

/// What per-part DRR nodes know about their part: the brick, and the grid its indices live on
/// (the volume's, or a coarser one after a downsampling pre-filter).
#[derive(Clone, Debug)]
pub struct BrickPart {
    pub brick: Brick,
    pub grid: crate::volume::Grid,
}

impl BrickPart {
    /// The part after box-averaging by `factor` (see [`Brick::coarsened`]).
    pub fn coarsened(&self, factor: usize) -> BrickPart {
        BrickPart {
            brick: self.brick.coarsened(factor),
            grid: self.grid.coarsened(factor),
        }
    }
}
