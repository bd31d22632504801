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

/// The thorax sampled on a `dims` grid covering 400 x 400 x 330 mm, centred on the origin.
pub fn thorax(dims: [usize; 3]) -> Volume {
    let extent = [400.0, 400.0, 330.0];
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
