//! A `RayMarch` with `materials` (issue 22): the march reads HU and integrates every material's
//! density in one pass, into an M-plane tile (plane m of view v at (m * views + v) * rows *
//! cols; g/cm³·mm). `Composite` adds such tiles plane by plane; `Polychromatic` (`packed`)
//! takes the M-plane image.
//!
//! ```ron
//! RayMarch(model: Trilinear, materials: (upper_hu: [-800, 350], density: Schneider))
//! ```
//!
//! Each sample (or cell) fetches its HU once, as the plain march fetches its value, and turns it
//! into a material (thresholds) and a density (the density curve), so the march keeps all its
//! fast paths (empty blocks skipped, int16 or half storage, images, segments). The brick is
//! stored less `base_hu`, the volume's smallest HU: its air then reads 0 and its empty blocks
//! are skipped as in the plain march, each skipped stretch adding base_hu's density. Exact and
//! nearest classify voxels, as one march per material does; trilinear interpolates the HU and
//! then classifies, which differs from interpolating each material's density where materials
//! meet (and beyond the volume's faces, where trilinear fades, the HU is base_hu).

use drr_engine::{Arg, ParamProblem};
use serde::{Deserialize, Serialize};

use super::occupancy::Solid;
use super::physics::{DensityCurve, check_density};
use super::storage::Storage;
use crate::kernels::MarchMaterialArgs;
use crate::physics::materials::MAX_MATERIALS;
use crate::volume::Volume;

/// How HU become materials: material k for HU <= `upper_hu[k]` (ascending), the last above
/// every bound; its density from `density`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarchMaterials {
    pub upper_hu: Vec<f32>,
    #[serde(default)]
    pub density: DensityCurve,
}

impl MarchMaterials {
    /// The tile's planes: one per material.
    pub fn channels(&self) -> usize {
        (self.upper_hu.len() + 1).min(MAX_MATERIALS)
    }

    pub(crate) fn check(&self, out: &mut Vec<ParamProblem>) {
        let mut inner = Vec::new();
        check_density(0, &self.upper_hu, &mut inner);
        // Only the bounds can be wrong: the index checked is 0.
        out.extend(inner.into_iter().map(|p| ParamProblem {
            field: "materials.upper_hu",
            ..p
        }));
    }

    /// The kernel's material arguments, for a brick stored less `base_hu`.
    pub fn kernel_args(&self, base_hu: f32) -> MarchMaterialArgs {
        let points = self.density.model().kernel_points();
        let col = |c: usize| {
            let mut v = [0f32; 4];
            for (x, p) in v.iter_mut().zip(&points) {
                *x = p[c];
            }
            v
        };
        let mut upper_hu = [0f32; 4];
        for (u, t) in upper_hu.iter_mut().zip(&self.upper_hu) {
            *u = *t;
        }
        MarchMaterialArgs {
            channels: self.channels(),
            upper_hu,
            knot_hu: col(0),
            knot_rho: col(1),
            knot_slope: col(2),
            knots: points.len().min(4) as i32,
            base_hu,
        }
    }
}

/// march.cl's MATERIAL_ARGS (after `qscale`, whose second float holds base_hu).
pub(crate) fn launch_args(a: &MarchMaterialArgs) -> Vec<Arg> {
    vec![
        Arg::F32x4(a.upper_hu),
        Arg::F32x4(a.knot_hu),
        Arg::F32x4(a.knot_rho),
        Arg::F32x4(a.knot_slope),
        Arg::I32x4([a.knots, 0, 0, 0]),
    ]
}

/// The HU a material march stores its bricks relative to: the volume's smallest (its air or
/// padding), the same for every brick so that bricks add up to the whole; 0 for an empty or
/// all-NaN volume.
pub fn base_hu(volume: &Volume) -> f32 {
    let data = volume.data.as_slice();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = data.len().div_ceil(threads).max(1 << 20);
    let min = std::thread::scope(|s| {
        let parts: Vec<_> = data
            .chunks(chunk)
            .map(|c| s.spawn(move || c.iter().fold(f32::INFINITY, |m, &v| m.min(v))))
            .collect();
        parts
            .into_iter()
            .map(|p| p.join().unwrap_or(f32::INFINITY))
            .fold(f32::INFINITY, f32::min)
    });
    if min.is_finite() { min } else { 0.0 }
}

/// Smallest and largest density (g/cm³) over HU in [lo, hi]: the curve is piecewise linear
/// (clamped at 0), so at the ends or a knot.
fn density_range(a: &MarchMaterialArgs, lo: f32, hi: f32) -> (f32, f32) {
    let knots = &a.knot_hu[..a.knots.clamp(0, 4) as usize];
    let inner = knots.iter().copied().filter(|&h| h > lo && h < hi);
    [lo, hi]
        .into_iter()
        .chain(inner)
        .map(|h| a.density(h))
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(m, x), d| {
            (m.min(d), x.max(d))
        })
}

/// The solid blocks of a material march's brick (see [`Solid`]): blocks whose every HU has a
/// density above 0, from the blocks' smallest HU (`block_min_hu`) and their occupancy (largest
/// |HU - base_hu|, or <= 0 where every HU is base_hu), widened by the storage's rounding. The
/// guard then checks each witness pixel's planes added up: the total density never cancels.
pub fn solid(
    a: &MarchMaterialArgs,
    block_min_hu: &[f32],
    occupancy: &[f32],
    blocks: [usize; 3],
    storage: Storage,
) -> Option<Solid> {
    let n: usize = blocks.iter().product();
    let (mins, occ) = (block_min_hu.get(..n)?, occupancy.get(..n)?);
    if mins.iter().chain(occ).any(|v| v.is_nan()) {
        return None;
    }
    let largest = occ.iter().copied().fold(0f32, f32::max);
    // HU the stored brick may read back beyond the voxels' own.
    let slack = match storage {
        Storage::F32 => 0.0,
        Storage::I16 => largest / 32767.0 * 1.01,
        Storage::F16 => largest / 1024.0,
    };
    let lowest = mins.iter().copied().fold(f32::INFINITY, f32::min);
    let (_, max_value) = density_range(a, lowest - slack, a.base_hu + largest + slack);
    let blocks_solid: Vec<([usize; 3], f32)> = (0..n)
        .filter_map(|i| {
            let hi = a.base_hu + occ[i].max(0.0);
            let (min_rho, _) = density_range(a, mins[i] - slack, hi + slack);
            (min_rho > 0.0 && min_rho.is_finite()).then(|| {
                let b = [
                    i % blocks[0],
                    i / blocks[0] % blocks[1],
                    i / (blocks[0] * blocks[1]),
                ];
                (b, min_rho)
            })
        })
        .collect();
    (!blocks_solid.is_empty() && max_value.is_finite()).then_some(Solid {
        blocks: blocks_solid,
        max_value,
    })
}

/// Planes in an image or tile of `bytes` whose one plane is `plane_floats` floats: what a
/// material march wrote (1 to 4), or an error naming the odd size.
pub(crate) fn planes_of(bytes: usize, plane_floats: usize, what: &str) -> Result<usize, String> {
    let plane = plane_floats.max(1) * 4;
    let m = bytes / plane;
    if bytes % plane != 0 || !(1..=MAX_MATERIALS).contains(&m) {
        return Err(format!(
            "{what}: {bytes} bytes is not 1 to {MAX_MATERIALS} planes of {plane_floats} floats"
        ));
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kernel's f32 density equals the model's (materials.rs) at and between the knots,
    /// and the range over an interval holds every density in it.
    #[test]
    fn kernel_density_and_ranges_follow_the_curve() {
        for curve in [DensityCurve::Schneider, DensityCurve::Linear] {
            let m = MarchMaterials {
                upper_hu: vec![-800.0, 350.0],
                density: curve,
            };
            let a = m.kernel_args(-1000.0);
            let points = curve.model().kernel_points();
            for i in 0..400 {
                let hu = -1500.0 + 9.7 * i as f32;
                assert_eq!(
                    a.density(hu),
                    crate::physics::materials::density_at(&points, hu),
                    "{hu}"
                );
                let want = crate::physics::materials::threshold_voxel(hu, &m.upper_hu, &points);
                assert_eq!(want[a.material(hu)], a.density(hu), "{hu}");
            }
            let (lo, hi) = density_range(&a, -1200.0, 900.0);
            for i in 0..=2100 {
                let d = a.density(-1200.0 + i as f32);
                assert!(d >= lo && d <= hi, "{d} outside [{lo}, {hi}]");
            }
            assert_eq!(lo, 0.0);
        }
    }
}
