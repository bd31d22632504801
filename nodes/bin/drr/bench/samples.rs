//! How much work a frame is: the samples a sampled march evaluates, the rate in the throughput
//! rows.

use drr::geometry::Projection;
use drr::reference;
use drr::volume::Volume;

/// Samples a sampled march evaluates for `p` (those whose voxel block holds non-air), counted
/// on every 4th pixel of each axis and scaled up: what the device must fetch per frame.
pub fn estimate_samples(volume: &Volume, p: &Projection, step_voxels: f32) -> f64 {
    const B: usize = 8;
    let d = volume.dims;
    let nb = [d[0].div_ceil(B), d[1].div_ceil(B), d[2].div_ceil(B)];
    let mut occupied = vec![false; nb[0] * nb[1] * nb[2]];
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                // HU above air, or any attenuation once converted.
                let v = volume.data[(z * d[1] + y) * d[0] + x];
                let air = if volume.units == drr::volume::Units::Hounsfield {
                    -1000.0
                } else {
                    0.0
                };
                if v > air {
                    occupied[((z / B) * nb[1] + y / B) * nb[0] + x / B] = true;
                }
            }
        }
    }
    let to_index = volume.index_from_world();
    let step_mm = step_voxels as f64 * volume.grid().min_spacing_mm();
    let world = volume.world_from_index();
    let sub = 4;
    let mut count = 0f64;
    for r in (0..p.rows).step_by(sub) {
        for c in (0..p.cols).step_by(sub) {
            let (o_w, d_w, t_end) = reference::pixel_ray(p, r, c, volume);
            let o = to_index.apply(o_w);
            let dir = to_index.linear(d_w);
            let len_mm = drr::geometry::norm(world.linear(dir));
            let dt = step_mm / len_mm;
            let mut t = 0.5 * dt;
            while t < t_end {
                let q = [o[0] + t * dir[0], o[1] + t * dir[1], o[2] + t * dir[2]];
                if (0..3).all(|k| q[k] >= 0.0 && q[k] < d[k] as f64) {
                    let b = [0, 1, 2].map(|k| q[k] as usize / B);
                    if occupied[(b[2] * nb[1] + b[1]) * nb[0] + b[0]] {
                        count += 1.0;
                    }
                }
                t += dt;
            }
        }
    }
    count * (sub * sub) as f64
}
