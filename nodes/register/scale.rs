//! The optimizers' parameters: the pose's change from the initial pose, in units that make
//! rotations and translations comparable.
//!
//! A rotation of 1 degree about the volume centre moves a point `r` mm from it by
//! r * pi / 180 mm; a translation of t mm moves every point by t. With one unit = 1 degree =
//! r pi / 180 mm (r: the body's RMS radius about the centre, ~100 mm for a thorax: 1 unit =
//! 1.75 mm), a unit step in any parameter moves the body by about the same amount, so one step
//! size (CMA-ES's sigma, the simplex's edge) and one tolerance fit all six. Parameter order:
//! [rx, ry, rz, tx, ty, tz] as `Pose` and `--pose` have them; the change is added to the
//! initial pose's angles (x first, degrees) and translation (mm).

use serde::{Deserialize, Serialize};

use crate::geometry::{Pose, Vec3, norm, sub};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamScale {
    pub deg_per_unit: f64,
    pub mm_per_unit: f64,
}

impl Default for ParamScale {
    /// A body of radius 100 mm: 1 unit = 1 degree = 1.745 mm.
    fn default() -> Self {
        ParamScale::for_radius(100.0)
    }
}

impl ParamScale {
    /// One unit = 1 degree = the arc a point `radius_mm` from the centre travels in it.
    pub fn for_radius(radius_mm: f64) -> ParamScale {
        ParamScale {
            deg_per_unit: 1.0,
            mm_per_unit: radius_mm * std::f64::consts::PI / 180.0,
        }
    }

    /// The scale for a body sampled by `points`: their RMS distance from `centre_mm`.
    pub fn for_points(points: &[Vec3], centre_mm: Vec3) -> ParamScale {
        let n = points.len().max(1) as f64;
        let ms = points
            .iter()
            .map(|p| norm(sub(*p, centre_mm)).powi(2))
            .sum::<f64>()
            / n;
        ParamScale::for_radius(ms.sqrt().max(1.0))
    }

    /// The pose `units` away from `initial`.
    pub fn pose(&self, initial: &Pose, units: &[f64]) -> Pose {
        let mut p = *initial;
        for k in 0..3 {
            p.rotation_deg[k] += units[k] * self.deg_per_unit;
            p.translation_mm[k] += units[3 + k] * self.mm_per_unit;
        }
        p
    }

    /// The units of `pose` relative to `initial` (the inverse of [`ParamScale::pose`]).
    pub fn units(&self, initial: &Pose, pose: &Pose) -> Vec<f64> {
        let r =
            (0..3).map(|k| (pose.rotation_deg[k] - initial.rotation_deg[k]) / self.deg_per_unit);
        let t =
            (0..3).map(|k| (pose.translation_mm[k] - initial.translation_mm[k]) / self.mm_per_unit);
        r.chain(t).collect()
    }

    pub(crate) fn check(&self) -> Result<(), super::RegisterError> {
        for (field, v) in [
            ("scale.deg_per_unit", self.deg_per_unit),
            ("scale.mm_per_unit", self.mm_per_unit),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(super::RegisterError::parameter(
                    field,
                    format!("{v} must be positive and finite"),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units_and_poses_round_trip_and_a_unit_moves_the_body_alike() {
        let s = ParamScale::for_radius(120.0);
        let initial = Pose {
            rotation_deg: [1.0, -2.0, 3.0],
            translation_mm: [10.0, 0.0, -5.0],
            centre_mm: None,
        };
        let u = [0.5, -1.0, 2.0, 3.0, -0.25, 1.0];
        let p = s.pose(&initial, &u);
        let back = s.units(&initial, &p);
        assert!(u.iter().zip(&back).all(|(a, b)| (a - b).abs() < 1e-12));
        // A point 120 mm from the centre moves 2.094 mm for one unit of rotation or
        // translation.
        let c = [0.0; 3];
        let x = [120.0, 0.0, 0.0];
        let moved = |units: [f64; 6]| {
            let a = s
                .pose(&Pose::default(), &units)
                .world_from_volume(c)
                .apply(x);
            norm(sub(a, x))
        };
        let rot = moved([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        let shift = moved([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
        assert!((rot - shift).abs() < 1e-4 * shift, "{rot} vs {shift}");
        assert!((shift - 2.0944).abs() < 1e-4);
    }
}
