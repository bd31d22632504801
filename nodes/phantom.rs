//! A procedurally generated thorax in Hounsfield units, so `drr render` needs no data: body
//! outline with a fat layer, lungs, heart, aorta, spine with discs, ribs and sternum, in air.

use crate::geometry::Vec3;
use crate::volume::{Units, Volume};

/// Ellipsoid test: sum of squared normalised distances.
fn ell(p: Vec3, c: Vec3, r: Vec3) -> f64 {
    ((p[0] - c[0]) / r[0]).powi(2) + ((p[1] - c[1]) / r[1]).powi(2) + ((p[2] - c[2]) / r[2]).powi(2)
}

/// HU at world point `p` (LPS mm, origin at the centre of the thorax; z superior).
pub fn thorax_hu(p: Vec3) -> f32 {
    let [x, y, z] = p;
    let half_len = 160.0;
    // Body: elliptic cylinder 340 x 240 mm, ends rounded off in z.
    let body = (x / 170.0).powi(2) + (y / 120.0).powi(2);
    if body > 1.0 || z.abs() > half_len {
        return -1000.0;
    }
    let mut hu = 40.0; // soft tissue
    if body > 0.85 {
        hu = -100.0; // subcutaneous fat
    }
    if body > 0.97 {
        hu = 20.0; // skin
    }
    // Lungs: two ellipsoids, taller than wide, posterior of the heart.
    let lung = |cx: f64| ell(p, [cx, 5.0, 10.0], [62.0, 80.0, 135.0]);
    if lung(-75.0) < 1.0 || lung(75.0) < 1.0 {
        hu = -850.0;
        // Vessels in the lungs.
        if ((x.abs() - 60.0).powi(2) + (y - 10.0).powi(2)).sqrt()
            < 4.0 + 2.0 * (z / 100.0).sin().abs()
        {
            hu = 40.0;
        }
    }
    // Heart, left-anterior, and the aorta behind it.
    if ell(p, [15.0, -30.0, -20.0], [55.0, 48.0, 60.0]) < 1.0 {
        hu = 45.0;
    }
    if ((x - 10.0).powi(2) + (y - 40.0).powi(2)).sqrt() < 13.0 && z > -100.0 {
        hu = 50.0;
    }
    // Spine: vertebral bodies with a cortical shell, separated by discs every 30 mm.
    let (sx, sy) = (0.0, 78.0);
    let rv = ((x - sx).powi(2) + ((y - sy) / 0.85).powi(2)).sqrt();
    if rv < 20.0 {
        let phase = (z + 1000.0) % 30.0;
        hu = if phase < 5.0 {
            80.0 // disc
        } else if rv > 17.0 {
            1100.0 // cortical bone
        } else {
            250.0 // cancellous bone
        };
    }
    // Posterior arch and spinous process.
    if (x - sx).abs() < 6.0 && y > sy + 16.0 && y < sy + 42.0 && (z + 1000.0) % 30.0 >= 8.0 {
        hu = 900.0;
    }
    // Sternum.
    if x.abs() < 14.0 && (y + 108.0).abs() < 6.0 && z < 110.0 && z > -90.0 {
        hu = 700.0;
    }
    // Ribs: curved tubes hugging the inner body wall, every 26 mm, sloping down anteriorly.
    let theta = y.atan2(x); // angle around the body axis
    let wall = 1.0 / ((theta.cos() / 160.0).powi(2) + (theta.sin() / 110.0).powi(2)).sqrt();
    let radial = (x * x + y * y).sqrt();
    if (radial - (wall - 14.0)).abs() < 5.0 && theta.sin() > -0.75 {
        // Anterior ends (negative y) sit lower than the posterior heads.
        let slope = 25.0 * (1.0 - theta.sin());
        let rz = (z + slope + 1000.0) % 26.0;
        if (rz - 13.0).abs() < 4.0 && z > -140.0 && z < 130.0 {
            hu = 1000.0;
        }
    }
    hu as f32
}

/// The largest phantom grid, in voxels: 8 GiB of float32, beyond any clinical CT.
pub const MAX_VOXELS: usize = 1 << 31;

/// Checks a phantom grid: every size at least 1, at most [`MAX_VOXELS`] in all (the phantom
/// functions panic on an empty grid and would abort allocating a huge one).
pub fn check_dims(dims: [usize; 3]) -> Result<(), crate::volume::VolumeError> {
    let bad = |message: String| crate::volume::VolumeError::Field {
        field: "dims",
        message,
    };
    if dims.contains(&0) {
        return Err(bad(format!("{dims:?}: every size must be at least 1")));
    }
    if dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .is_none_or(|n| n > MAX_VOXELS)
    {
        return Err(bad(format!("{dims:?}: at most {MAX_VOXELS} voxels")));
    }
    Ok(())
}

/// The thorax sampled on a `dims` grid covering 400 x 400 x 330 mm, centred on the origin.
pub fn thorax(dims: [usize; 3]) -> Volume {
    thorax_in(dims, [400.0, 400.0, 330.0])
}

/// The thorax in a clinical field of view: 500 x 500 mm axially (the body fills about a
/// third of it, the rest is air, as in a real CT) and 400 mm long.
pub fn body(dims: [usize; 3]) -> Volume {
    thorax_in(dims, [500.0, 500.0, 400.0])
}

/// drr bench's CT-like volume (HU) of `dims`, for its registration and register sections
/// (and the Python peers: `drr.Volume.ct_like`): the thorax over a 340 x 340 mm field (the
/// body fills most of it) and `dims[2]` slices of 2.5 mm, with +-15 HU of deterministic noise
/// (splitmix64 of the voxel index, so threads may take slabs of it: 2048x2048x1024 builds in
/// seconds).
pub fn ct_like(dims: [usize; 3]) -> Volume {
    let v = thorax_in(dims, [340.0, 340.0, 2.5 * dims[2] as f64]);
    let clean = v.data.as_slice();
    let mut noisy = vec![0f32; clean.len()];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = clean.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (ci, (dst, src)) in noisy.chunks_mut(chunk).zip(clean.chunks(chunk)).enumerate() {
            s.spawn(move || {
                for (k, (d, &x)) in dst.iter_mut().zip(src).enumerate() {
                    // splitmix64 of the index.
                    let mut z = ((ci * chunk + k) as u64).wrapping_add(0x9e37_79b9_7f4a_7c15);
                    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
                    z ^= z >> 31;
                    *d = x + ((z >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 30.0;
                }
            });
        }
    });
    let mut v = v;
    v.data = noisy.into();
    v
}

/// The thorax sampled on a `dims` grid covering `extent` mm, centred on the origin.
pub fn thorax_in(dims: [usize; 3], extent: [f64; 3]) -> Volume {
    let spacing = [
        extent[0] / dims[0] as f64,
        extent[1] / dims[1] as f64,
        extent[2] / dims[2] as f64,
    ];
    let origin = [
        -(dims[0] as f64 - 1.0) / 2.0 * spacing[0],
        -(dims[1] as f64 - 1.0) / 2.0 * spacing[1],
        -(dims[2] as f64 - 1.0) / 2.0 * spacing[2],
    ];
    let mut data = vec![0f32; dims[0] * dims[1] * dims[2]];
    let slab = dims[0] * dims[1];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk_slices = dims[2].div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (ci, chunk) in data.chunks_mut(slab * chunk_slices).enumerate() {
            s.spawn(move || {
                for (k, v) in chunk.iter_mut().enumerate() {
                    let z = ci * chunk_slices + k / slab;
                    let y = (k % slab) / dims[0];
                    let x = k % dims[0];
                    let p = [
                        origin[0] + x as f64 * spacing[0],
                        origin[1] + y as f64 * spacing[1],
                        origin[2] + z as f64 * spacing[2],
                    ];
                    *v = thorax_hu(p);
                }
            });
        }
    });
    Volume::new(
        dims,
        spacing,
        origin,
        Volume::identity_direction(),
        Units::Hounsfield,
        data,
    )
    .expect("valid phantom")
}

/// An ellipsoid of constant density: points x with |A (x - centre)| <= 1, where A scales by the
/// inverse semi-axes after rotating the world into the ellipsoid's frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ellipsoid {
    pub centre_mm: Vec3,
    pub semi_axes_mm: Vec3,
    /// Columns: the ellipsoid's axes in the world (a rotation).
    pub axes: [[f64; 3]; 3],
    /// Added to whatever lies below (1/mm when rendered with --hu-conversion none).
    pub density: f64,
}

impl Ellipsoid {
    /// The point in the ellipsoid's unit-sphere coordinates.
    fn local(&self, p: Vec3) -> Vec3 {
        let d = [
            p[0] - self.centre_mm[0],
            p[1] - self.centre_mm[1],
            p[2] - self.centre_mm[2],
        ];
        // axes^T d, then divide by the semi-axes.
        [0, 1, 2].map(|k| {
            (self.axes[0][k] * d[0] + self.axes[1][k] * d[1] + self.axes[2][k] * d[2])
                / self.semi_axes_mm[k]
        })
    }

    pub fn contains(&self, p: Vec3) -> bool {
        let q = self.local(p);
        q[0] * q[0] + q[1] * q[1] + q[2] * q[2] <= 1.0
    }

    /// Length (in units of |d|) of the segment of o + t d, t in [t0, t1], inside the ellipsoid.
    pub fn chord(&self, o: Vec3, d: Vec3, t0: f64, t1: f64) -> f64 {
        let q0 = self.local(o);
        let end = self.local([o[0] + d[0], o[1] + d[1], o[2] + d[2]]);
        let qd = [end[0] - q0[0], end[1] - q0[1], end[2] - q0[2]];
        let a = qd[0] * qd[0] + qd[1] * qd[1] + qd[2] * qd[2];
        let b = 2.0 * (q0[0] * qd[0] + q0[1] * qd[1] + q0[2] * qd[2]);
        let c = q0[0] * q0[0] + q0[1] * q0[1] + q0[2] * q0[2] - 1.0;
        let disc = b * b - 4.0 * a * c;
        if a <= 0.0 || disc <= 0.0 {
            return 0.0;
        }
        let s = disc.sqrt();
        let (ta, tb) = (
            ((-b - s) / (2.0 * a)).max(t0),
            ((-b + s) / (2.0 * a)).min(t1),
        );
        (tb - ta).max(0.0)
    }
}

/// The 3D Shepp-Logan head phantom (Kak and Slaney's ellipsoids with the higher-contrast
/// "modified" densities), scaled so the skull's semi-axes are `scale_mm` x (0.69, 0.92, 0.81).
/// Rotations are about the world z axis.
pub fn shepp_logan_3d(scale_mm: f64) -> Vec<Ellipsoid> {
    // density, semi-axes (a, b, c), centre (x, y, z), rotation about z in degrees
    const E: [(f64, [f64; 3], [f64; 3], f64); 10] = [
        (1.0, [0.69, 0.92, 0.81], [0.0, 0.0, 0.0], 0.0),
        (-0.8, [0.6624, 0.874, 0.78], [0.0, -0.0184, 0.0], 0.0),
        (-0.2, [0.11, 0.31, 0.22], [0.22, 0.0, 0.0], -18.0),
        (-0.2, [0.16, 0.41, 0.28], [-0.22, 0.0, 0.0], 18.0),
        (0.1, [0.21, 0.25, 0.41], [0.0, 0.35, -0.15], 0.0),
        (0.1, [0.046, 0.046, 0.05], [0.0, 0.1, 0.25], 0.0),
        (0.1, [0.046, 0.046, 0.05], [0.0, -0.1, 0.25], 0.0),
        (0.1, [0.046, 0.023, 0.05], [-0.08, -0.605, 0.0], 0.0),
        (0.1, [0.023, 0.023, 0.02], [0.0, -0.606, 0.0], 0.0),
        (0.1, [0.023, 0.046, 0.02], [0.06, -0.605, 0.0], 0.0),
    ];
    E.iter()
        .map(|&(density, axes, c, phi)| {
            let (s, co) = phi.to_radians().sin_cos();
            Ellipsoid {
                centre_mm: c.map(|v| v * scale_mm),
                semi_axes_mm: axes.map(|v| v * scale_mm),
                axes: [[co, -s, 0.0], [s, co, 0.0], [0.0, 0.0, 1.0]],
                // Densities in 1/mm for a head-sized attenuation (water-like skull interior).
                density: density * 0.02,
            }
        })
        .collect()
}

/// Ellipsoids sampled on a grid centred on the origin: each voxel is the mean density of
/// `supersample`^3 points spread over its cell (a partial-volume estimate).
pub fn voxelize(
    ellipsoids: &[Ellipsoid],
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    supersample: usize,
) -> Volume {
    let n = supersample.max(1);
    let origin = [0, 1, 2].map(|k| -(dims[k] as f64 - 1.0) / 2.0 * spacing_mm[k]);
    let mut data = Vec::with_capacity(dims.iter().product());
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let mut sum = 0.0;
                for sz in 0..n {
                    for sy in 0..n {
                        for sx in 0..n {
                            let off = |i: usize, s: usize, k: usize| {
                                origin[k]
                                    + (i as f64 + (s as f64 + 0.5) / n as f64 - 0.5) * spacing_mm[k]
                            };
                            let p = [off(x, sx, 0), off(y, sy, 1), off(z, sz, 2)];
                            sum += ellipsoids
                                .iter()
                                .filter(|e| e.contains(p))
                                .map(|e| e.density)
                                .sum::<f64>();
                        }
                    }
                }
                data.push((sum / (n * n * n) as f64) as f32);
            }
        }
    }
    Volume::new(
        dims,
        spacing_mm,
        origin,
        Volume::identity_direction(),
        Units::MuPerMm,
        data,
    )
    .expect("valid grid")
}

/// Analytic line integrals (mm x 1/mm) of the ellipsoids for every pixel of `p`: what a
/// perfect renderer of the continuous phantom gives.
pub fn analytic_projection(ellipsoids: &[Ellipsoid], p: &crate::geometry::Projection) -> Vec<f64> {
    use crate::geometry::{Source, norm, scale, sub};
    let mut out = Vec::with_capacity(p.rows * p.cols);
    for r in 0..p.rows {
        for c in 0..p.cols {
            let q = p.pixel_centre(r as f64, c as f64);
            let (o, d, t1) = match p.source {
                Source::Point(s) => (s, sub(q, s), 1.0),
                // Far enough back to cover any phantom within 10 m.
                Source::Direction(u) => (sub(q, scale(u, 1e4)), scale(u, 1e4), 2.0),
            };
            let len = norm(d);
            out.push(
                ellipsoids
                    .iter()
                    .map(|e| e.density * e.chord(o, d, 0.0, t1) * len)
                    .sum(),
            );
        }
    }
    out
}
