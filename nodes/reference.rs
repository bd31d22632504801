//! Float64 references, independent of the kernels: what the images should be, for tests and for
//! the benchmark's error columns.
//!
//! `exact` is Siddon's original method: every crossing of every voxel plane along the ray,
//! sorted, each segment assigned to the voxel holding its midpoint. It shares no code with the
//! incremental walk in march.cl.

use crate::geometry::{Projection, Source, Vec3, add, norm, scale, sub};
use crate::volume::Volume;

/// The ray of pixel (row, col) as (origin, direction) in world mm; t runs over [0, t_end].
pub fn pixel_ray(p: &Projection, row: usize, col: usize, volume: &Volume) -> (Vec3, Vec3, f64) {
    let q = p.pixel_centre(row as f64, col as f64);
    match p.source {
        Source::Point(s) => (s, sub(q, s), 1.0),
        Source::Direction(d) => {
            let reach = norm(sub(q, volume.centre_mm())) + volume.diagonal_mm() + 1.0;
            let d = scale(d, reach);
            (sub(q, d), d, 2.0)
        }
    }
}

/// Exact radiological path through piecewise-constant voxels, per pixel (row-major).
pub fn exact(volume: &Volume, p: &Projection) -> Vec<f64> {
    let to_index = volume.index_from_world();
    let world = volume.world_from_index();
    let mut out = Vec::with_capacity(p.rows * p.cols);
    for r in 0..p.rows {
        for c in 0..p.cols {
            let (o_w, d_w, t_end) = pixel_ray(p, r, c, volume);
            let o = to_index.apply(o_w);
            let d = to_index.linear(d_w);
            let mm_per_t = norm(world.linear(d));
            out.push(exact_ray(volume, o, d, t_end) * mm_per_t);
        }
    }
    out
}

/// Sum of value x parameter length over the cells of the ray o + t d (index coordinates),
/// t in [0, t_end].
pub fn exact_ray(volume: &Volume, o: Vec3, d: Vec3, t_end: f64) -> f64 {
    let n = volume.dims;
    // Clip to the grid's cells [-1/2, n - 1/2).
    let (mut t0, mut t1) = (0.0f64, t_end);
    for a in 0..3 {
        let (lo, hi) = (-0.5, n[a] as f64 - 0.5);
        if d[a] == 0.0 {
            if !(o[a] >= lo && o[a] < hi) {
                return 0.0;
            }
            continue;
        }
        let (x, y) = ((lo - o[a]) / d[a], (hi - o[a]) / d[a]);
        t0 = t0.max(x.min(y));
        t1 = t1.min(x.max(y));
    }
    if t0 >= t1 {
        return 0.0;
    }
    let mut ts = vec![t0, t1];
    for a in 0..3 {
        if d[a] == 0.0 {
            continue;
        }
        for k in 0..=n[a] {
            let t = (k as f64 - 0.5 - o[a]) / d[a];
            if t > t0 && t < t1 {
                ts.push(t);
            }
        }
    }
    ts.sort_by(f64::total_cmp);
    let mut sum = 0.0;
    for w in ts.windows(2) {
        let (a, b) = (w[0], w[1]);
        if b <= a {
            continue;
        }
        let m = add(o, scale(d, 0.5 * (a + b)));
        let idx: Vec<i64> = m.iter().map(|x| (x + 0.5).floor() as i64).collect();
        if (0..3).all(|k| idx[k] >= 0 && (idx[k] as usize) < n[k]) {
            sum += volume.at(idx[0] as usize, idx[1] as usize, idx[2] as usize) as f64 * (b - a);
        }
    }
    sum
}

/// Exact chord length (mm) of each pixel's ray through an axis-aligned box given by its
/// world-space corners `lo`, `hi` (for volumes with identity direction).
pub fn box_chords(p: &Projection, volume: &Volume, lo: Vec3, hi: Vec3) -> Vec<f64> {
    let mut out = Vec::with_capacity(p.rows * p.cols);
    for r in 0..p.rows {
        for c in 0..p.cols {
            let (o, d, t_end) = pixel_ray(p, r, c, volume);
            let (mut t0, mut t1) = (0.0f64, t_end);
            let mut miss = false;
            for a in 0..3 {
                if d[a] == 0.0 {
                    miss |= !(o[a] >= lo[a] && o[a] <= hi[a]);
                    continue;
                }
                let (x, y) = ((lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]);
                t0 = t0.max(x.min(y));
                t1 = t1.min(x.max(y));
            }
            out.push(if miss || t1 <= t0 {
                0.0
            } else {
                (t1 - t0) * norm(d)
            });
        }
    }
    out
}

/// Line integral of the trilinear interpolant of the voxels (zero outside the grid, so it
/// fades to zero over one voxel beyond the outer voxel centres), per pixel (row-major): what the
/// `Trilinear` model converges to as its step shrinks.
pub fn trilinear(volume: &Volume, p: &Projection) -> Vec<f64> {
    let to_index = volume.index_from_world();
    let world = volume.world_from_index();
    let mut out = Vec::with_capacity(p.rows * p.cols);
    for r in 0..p.rows {
        for c in 0..p.cols {
            let (o_w, d_w, t_end) = pixel_ray(p, r, c, volume);
            let o = to_index.apply(o_w);
            let d = to_index.linear(d_w);
            out.push(trilinear_ray(volume, o, d, t_end) * norm(world.linear(d)));
        }
    }
    out
}

/// Integral over t in [0, t_end] of the trilinear interpolant along o + t d (index
/// coordinates), in units of t. Between crossings of the planes through voxel centres the
/// interpolant is a product of three linear functions of t, a cubic, which Simpson's rule
/// integrates exactly.
pub fn trilinear_ray(volume: &Volume, o: Vec3, d: Vec3, t_end: f64) -> f64 {
    let n = volume.dims;
    // The interpolant's support: [-1, n] per axis.
    let (mut t0, mut t1) = (0.0f64, t_end);
    for a in 0..3 {
        let (lo, hi) = (-1.0, n[a] as f64);
        if d[a] == 0.0 {
            if !(o[a] > lo && o[a] < hi) {
                return 0.0;
            }
            continue;
        }
        let (x, y) = ((lo - o[a]) / d[a], (hi - o[a]) / d[a]);
        t0 = t0.max(x.min(y));
        t1 = t1.min(x.max(y));
    }
    if t0 >= t1 {
        return 0.0;
    }
    let mut ts = vec![t0, t1];
    for a in 0..3 {
        if d[a] == 0.0 {
            continue;
        }
        for k in 0..n[a] {
            let t = (k as f64 - o[a]) / d[a];
            if t > t0 && t < t1 {
                ts.push(t);
            }
        }
    }
    ts.sort_by(f64::total_cmp);
    let voxel = |x: i64, y: i64, z: i64| {
        let inside = x >= 0
            && y >= 0
            && z >= 0
            && (x as usize) < n[0]
            && (y as usize) < n[1]
            && (z as usize) < n[2];
        if inside {
            volume.at(x as usize, y as usize, z as usize) as f64
        } else {
            0.0
        }
    };
    let f = |t: f64| {
        let q = add(o, scale(d, t));
        let base = q.map(f64::floor);
        let w = [q[0] - base[0], q[1] - base[1], q[2] - base[2]];
        let (x, y, z) = (base[0] as i64, base[1] as i64, base[2] as i64);
        let mut v = 0.0;
        for corner in 0..8 {
            let (i, j, k) = (corner & 1, corner >> 1 & 1, corner >> 2 & 1);
            let wt = [(i, w[0]), (j, w[1]), (k, w[2])]
                .iter()
                .map(|&(s, w)| if s == 1 { w } else { 1.0 - w })
                .product::<f64>();
            v += wt * voxel(x + i as i64, y + j as i64, z + k as i64);
        }
        v
    };
    ts.windows(2)
        .filter(|w| w[1] > w[0])
        .map(|w| (w[1] - w[0]) / 6.0 * (f(w[0]) + 4.0 * f(0.5 * (w[0] + w[1])) + f(w[1])))
        .sum()
}
