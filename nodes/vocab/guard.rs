//! The guard against silent zeros: a march that did not run, or read no data, leaves its tile
//! at zero, and an image with a hole where the anatomy should be is worse than an error.
//!
//! A zero tile is often legitimate (a brick whose contents the view's rays miss, a sparse object
//! between rays), so the guard only looks at pixels that provably cannot be zero. Setup finds
//! the brick's *solid* blocks: occupancy blocks whose every voxel, with the apron interpolation
//! reads, is positive, in a brick with no negative voxel (so nothing along a ray cancels). Each
//! frame the march picks a few *witness* pixels whose rays cross the inner part of a solid block
//! (a quarter voxel in from its faces and from the brick's region) over more than one sample
//! step. Such a ray takes a sample inside the block, and every sample or cell there is positive
//! for each ray model (nearest, trilinear: all eight corners lie in the block; exact: every cell
//! it crosses), so its pixel is positive. A witness pixel of 0 fails the frame, naming the
//! instance, its device and the block.
//!
//! The check reads the tile where the plan copies it to the host unchanged (the default
//! pipeline composites on the host); a tile changed in place by a post-filter, composited on a
//! device, or streamed is not checked.

use serde::Serialize;

use super::occupancy::{OCC_SHIFT, Solid};
use super::{TileRect, View};
use crate::brick::{BrickPart, Model};
use crate::geometry::{Source, Vec3, norm, scale, sub};

/// Witnesses checked per tile: a few, spread over the brick's solid blocks.
pub const WITNESSES_PER_TILE: usize = 4;
/// Solid blocks tried per frame when looking for witnesses.
const CANDIDATES_PER_FRAME: usize = 64;
/// How far inside a solid block (and the brick's region) a witness ray must pass, in voxels:
/// a margin for the kernel's f32 ray against this f64 one.
const MARGIN_VOXELS: f64 = 0.25;

/// A pixel of a tile that cannot be zero, and why.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Witness {
    /// The view of a batch (0 for a single view) and the pixel.
    pub view: usize,
    pub row: usize,
    pub col: usize,
    /// The solid block its ray crosses (stored-brick block index) and its smallest value.
    pub block: [usize; 3],
    pub min_value: f32,
    /// Length of the ray inside the block's inner part, mm.
    pub chord_mm: f64,
}

/// The witnesses of a brick's tile for this view (`view_index` in its batch): pixels of `rect`
/// whose rays cross a solid block's inner part over more than one sample step (exact walk: over
/// a hundredth of a voxel).
pub fn witnesses(
    part: &BrickPart,
    model: Model,
    step_voxels: f32,
    view: &View,
    rect: TileRect,
    solid: &Solid,
    view_index: usize,
) -> Vec<Witness> {
    let (grid, brick, shift) = (&part.grid, &part.brick, OCC_SHIFT);
    let mut out: Vec<Witness> = Vec::new();
    let Some((world, to_index)) = view.grid_transforms(grid) else {
        return out;
    };
    let proj = &view.projection;
    let (lo, hi) = brick.region(model);
    let step_mm = (step_voxels as f64 * grid.min_spacing_mm()) as f32 as f64;
    let stride = solid.blocks.len().div_ceil(CANDIDATES_PER_FRAME).max(1);
    for &(b, min_value) in solid.blocks.iter().step_by(stride) {
        if out.len() == WITNESSES_PER_TILE {
            break;
        }
        // The block's voxels (as block_min read them), less the margin, inside the region.
        let mut e_lo = [0f64; 3];
        let mut e_hi = [0f64; 3];
        for a in 0..3 {
            let g0 = (brick.stored_start[a] + (b[a] << shift)) as f64;
            let g1 = (brick.stored_start[a] + (b[a] << shift) + (1 << shift))
                .min(brick.stored_end[a] - 1) as f64;
            e_lo[a] = g0.max(lo[a] as f64) + MARGIN_VOXELS;
            e_hi[a] = g1.min(hi[a] as f64) - MARGIN_VOXELS;
        }
        if (0..3).any(|a| e_lo[a] >= e_hi[a]) {
            continue;
        }
        let centre = [0, 1, 2].map(|a| (e_lo[a] + e_hi[a]) / 2.0);
        let Some((r, c)) = proj.project(world.apply(centre)) else {
            continue;
        };
        let (r, c) = (r.round(), c.round());
        let inside = r >= rect.row0 as f64
            && c >= rect.col0 as f64
            && r < (rect.row0 + rect.rows) as f64
            && c < (rect.col0 + rect.cols) as f64;
        if !inside || out.iter().any(|w| w.row as f64 == r && w.col as f64 == c) {
            continue;
        }
        let pixel = proj.pixel_centre(r, c);
        // The ray as the march runs it: source (or far upstream) to the pixel, A + s B.
        let (a_w, b_w, s_max): (Vec3, Vec3, f64) = match proj.source {
            Source::Point(src) => (src, sub(pixel, src), 1.0),
            Source::Direction(u) => (pixel, scale(u, -1.0), f64::INFINITY),
        };
        let (a_i, b_i) = (to_index.apply(a_w), to_index.linear(b_w));
        let (mut s0, mut s1) = (0f64, s_max);
        for k in 0..3 {
            if b_i[k] == 0.0 {
                if a_i[k] <= e_lo[k] || a_i[k] >= e_hi[k] {
                    s1 = s0 - 1.0;
                }
                continue;
            }
            let (t0, t1) = ((e_lo[k] - a_i[k]) / b_i[k], (e_hi[k] - a_i[k]) / b_i[k]);
            s0 = s0.max(t0.min(t1));
            s1 = s1.min(t0.max(t1));
        }
        if s1.is_nan() || s1 <= s0 || !s1.is_finite() {
            continue;
        }
        let chord_mm = (s1 - s0) * norm(b_w);
        let enough = match model {
            Model::Exact => (s1 - s0) * norm(b_i) > 0.01,
            // An open stretch longer than the sample spacing holds a sample.
            Model::Trilinear | Model::Nearest => chord_mm > step_mm * 1.01 + 1e-9,
        };
        if enough {
            out.push(Witness {
                view: view_index,
                row: r as usize,
                col: c as usize,
                block: b,
                min_value,
                chord_mm,
            });
        }
    }
    out
}

/// The largest line integral any ray can collect in a brick: its largest value over the
/// diagonal of its stored box, plus two sample steps of slack (a sampled march may take one
/// sample more than the chord holds), and 1% for rounding and int16/half dequantisation.
pub fn tile_bound(part: &BrickPart, max_value: f32, step_voxels: f32) -> f32 {
    let sp = part.grid.spacing_mm;
    let diag_mm = (0..3)
        .map(|a| {
            let n = (part.brick.stored_end[a] - part.brick.stored_start[a]) as f64;
            (n * sp[a]).powi(2)
        })
        .sum::<f64>()
        .sqrt();
    let slack_mm = 2.0 * step_voxels.max(0.0) as f64 * part.grid.min_spacing_mm();
    (max_value as f64 * (diag_mm + slack_mm) * 1.01) as f32
}

/// The witnesses a frame recorded for one tile (metadata between recording and checking).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TileWitnesses {
    pub brick: usize,
    pub rect: TileRect,
    /// Views in the frame: the tile holds one `rect` per view, one after the other.
    pub views: usize,
    pub witnesses: Vec<Witness>,
    /// No pixel can exceed this (`tile_bound`): more means the tile holds garbage.
    pub bound: f32,
    /// The tile stays on its device: only the witnesses' values come back (`pick`), in order.
    pub picked: bool,
    /// Planes of a material march (channel after channel, each `views` rects): a witness is
    /// the sum of its pixel's planes, since the guard knows the total density.
    pub channels: usize,
}

impl TileWitnesses {
    /// Fails when a witness pixel of `tile` (the rect's pixels, row-major) is 0, or a pixel is
    /// NaN or beyond the bound (memory the march never wrote).
    pub fn check(&self, tile: &[f32]) -> Result<(), String> {
        let rect = self.rect;
        let plane = rect.pixels() * self.views.max(1);
        let pixels = &tile[..(plane * self.channels.max(1)).min(tile.len())];
        // An infinite bound (a brick whose largest line integral overflows f32) lets inf through:
        // later steps refuse it or take exp(-inf) = 0.
        let bound = self.bound;
        if let Some(j) = first_failing(pixels, |v| v.abs() <= bound) {
            let i = j % rect.pixels().max(1);
            return Err(format!(
                "implausible tile: pixel (row {}, col {}) of brick {}'s tile is {:e}, beyond the largest line \
                 integral through the brick ({:e}: its largest value over its diagonal). The march did not run \
                 or wrote garbage",
                rect.row0 + i / rect.cols.max(1),
                rect.col0 + i % rect.cols.max(1),
                self.brick,
                pixels[j],
                self.bound
            ));
        }
        let at = |w: &Witness| {
            w.view * rect.pixels() + (w.row - rect.row0) * rect.cols + (w.col - rect.col0)
        };
        let Some(w) = self.witnesses.iter().find(|w| {
            let planes = (0..self.channels.max(1)).map(|c| tile.get(at(w) + c * plane));
            planes.sum::<Option<f32>>().is_some_and(|v| v == 0.0)
        }) else {
            return Ok(());
        };
        let zeros = pixels.iter().filter(|v| **v == 0.0).count();
        let extent = if zeros == pixels.len() {
            format!("the whole {}x{} tile is 0", rect.rows, rect.cols)
        } else {
            format!("{zeros} of its {} pixels are 0", pixels.len())
        };
        Err(self.silent_zero(w, &extent))
    }

    /// As [`TileWitnesses::check`], for the witnesses' values alone (`values[i]` of
    /// `witnesses[i]`): a tile added up on its device.
    pub fn check_picked(&self, values: &[f32]) -> Result<(), String> {
        for (w, &v) in self.witnesses.iter().zip(values) {
            if v.is_nan() || v.abs() > self.bound {
                return Err(format!(
                    "implausible tile: pixel (row {}, col {}) of brick {}'s tile is {v:e}, beyond the largest \
                     line integral through the brick ({:e}: its largest value over its diagonal). The march \
                     did not run or wrote garbage",
                    w.row, w.col, self.brick, self.bound
                ));
            }
            if v == 0.0 {
                return Err(self.silent_zero(w, "the tile stayed on its device"));
            }
        }
        Ok(())
    }

    fn silent_zero(&self, w: &Witness, extent: &str) -> String {
        format!(
            "silent zeros: pixel (row {}, col {}) of brick {}'s tile is 0, but its ray crosses {:.3} mm of \
             block {:?}, whose voxels are all at least {:e}; {extent}. The march did not run or read no data",
            w.row, w.col, self.brick, w.chord_mm, w.block, w.min_value
        )
    }
}

/// Index of the first value that fails `ok` (NaN fails any comparison), scanning in chunks
/// whose test has no early exit, so that it vectorises: the per-frame checks of a 512² image
/// cost microseconds instead of a branch per pixel.
pub fn first_failing(values: &[f32], ok: impl Fn(f32) -> bool + Copy) -> Option<usize> {
    const CHUNK: usize = 256;
    values
        .chunks(CHUNK)
        .position(|c| !c.iter().fold(true, |all, &v| all & ok(v)))
        .and_then(|k| {
            let start = k * CHUNK;
            values[start..]
                .iter()
                .position(|&v| !ok(v))
                .map(|i| start + i)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiles(bound: f32) -> TileWitnesses {
        let rect = TileRect {
            row0: 10,
            col0: 20,
            rows: 2,
            cols: 3,
        };
        let witnesses = vec![Witness {
            view: 0,
            row: 11,
            col: 21,
            block: [0; 3],
            min_value: 1.0,
            chord_mm: 2.0,
        }];
        TileWitnesses {
            brick: 0,
            rect,
            views: 1,
            witnesses,
            bound,
            picked: false,
            channels: 1,
        }
    }

    /// A batch's tile holds one rectangle per view: a witness of view 1 is read in the second,
    /// and the bound holds over all of them.
    #[test]
    fn batch_witnesses_are_read_in_their_view_s_tile() {
        let mut t = tiles(5.0);
        t.views = 2;
        t.witnesses[0].view = 1;
        let mut tile = [0f32; 12];
        tile[6 + 4] = 1.0;
        assert!(t.check(&tile).is_ok());
        tile[4] = 1.0;
        tile[6 + 4] = 0.0;
        let e = t.check(&tile).unwrap_err();
        assert!(e.starts_with("silent zeros: pixel (row 11, col 21)"), "{e}");
        tile[6 + 4] = 1.0;
        tile[6 + 2] = 9.0;
        let e = t.check(&tile).unwrap_err();
        assert!(
            e.starts_with("implausible tile: pixel (row 10, col 22) of brick 0's tile is 9e0"),
            "{e}"
        );
    }

    #[test]
    fn picked_witness_values_fail_as_the_whole_tile_would() {
        let t = tiles(5.0);
        // One witness: the values past it are the pick's padding.
        assert!(t.check_picked(&[1.0, 0.0, 0.0, 0.0]).is_ok());
        assert!(t.check_picked(&[5.0, 0.0, 0.0, 0.0]).is_ok());
        let e = t.check_picked(&[0.0, 1.0, 1.0, 1.0]).unwrap_err();
        assert!(
            e.starts_with("silent zeros: pixel (row 11, col 21)")
                && e.contains("the tile stayed on its device"),
            "{e}"
        );
        for bad in [f32::NAN, f32::INFINITY, -6.0, 5.1] {
            let e = t.check_picked(&[bad, 0.0, 0.0, 0.0]).unwrap_err();
            assert!(
                e.starts_with("implausible tile: pixel (row 11, col 21)"),
                "{e}"
            );
        }
        assert!(tiles(f32::INFINITY).check_picked(&[f32::INFINITY]).is_ok());
        assert!(tiles(f32::INFINITY).check_picked(&[f32::NAN]).is_err());
    }

    #[test]
    fn zero_witnesses_and_values_beyond_the_bound_fail() {
        let t = tiles(5.0);
        assert!(t.check(&[0.0, 0.0, 0.0, 0.0, 1.0, 5.0]).is_ok());
        let e = t.check(&[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap_err();
        assert!(e.starts_with("silent zeros: pixel (row 11, col 21)"), "{e}");
        let e = t.check(&[0.0, 0.0, 5.1, 0.0, 1.0, 0.0]).unwrap_err();
        assert!(
            e.starts_with("implausible tile: pixel (row 10, col 22)"),
            "{e}"
        );
        for bad in [f32::NAN, f32::INFINITY, -6.0] {
            assert!(
                t.check(&[0.0, 0.0, 0.0, bad, 1.0, 0.0])
                    .unwrap_err()
                    .starts_with("implausible")
            );
        }
        // A brick whose line integrals overflow: inf is what it renders, NaN never.
        let t = tiles(f32::INFINITY);
        assert!(t.check(&[0.0, 0.0, 0.0, f32::INFINITY, 1.0, 0.0]).is_ok());
        assert!(t.check(&[0.0, 0.0, 0.0, f32::NAN, 1.0, 0.0]).is_err());
    }

    #[test]
    fn first_failing_finds_the_first_bad_value_in_any_chunk() {
        let finite = |v: f32| v.is_finite();
        let mut v = vec![1.0f32; 1000];
        assert_eq!(first_failing(&v, finite), None);
        assert_eq!(first_failing(&[], finite), None);
        v[999] = f32::INFINITY;
        assert_eq!(first_failing(&v, finite), Some(999));
        v[300] = f32::NAN;
        v[700] = f32::NAN;
        assert_eq!(first_failing(&v, finite), Some(300));
        v[0] = f32::NEG_INFINITY;
        assert_eq!(first_failing(&v, finite), Some(0));
        // NaN fails a bound too.
        let bounded = |x: f32| x.abs() <= 2.0;
        assert_eq!(first_failing(&[1.0, -2.0, f32::NAN, 3.0], bounded), Some(2));
        assert_eq!(first_failing(&[1.0, -2.5], bounded), Some(1));
    }
}
