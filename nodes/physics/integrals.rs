//! Float64 reference of the M-channel march: per pixel, the line integral of each material's
//! density, g/cm³·mm (density times path length in mm, what the march's mm steps sum; ×0.1 is
//! g/cm²). Each channel goes through `crate::reference`, so it is the same exact (Siddon) or
//! trilinear model the single-channel tests use.

use super::materials::MaterialVolume;
use crate::geometry::Projection;
use crate::reference;

/// Which interpolant of the voxels is integrated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LineModel {
    /// Piecewise-constant voxels, exact chords (`reference::exact`).
    Exact,
    /// The trilinear interpolant (`reference::trilinear`), what `Trilinear` marches converge to.
    Trilinear,
}

/// Per pixel (row-major), the M line integrals of density, g/cm³·mm; channels beyond M are 0.
pub fn line_integrals(mv: &MaterialVolume, p: &Projection, model: LineModel) -> Vec<[f64; 4]> {
    let mut out = vec![[0.0; 4]; p.rows * p.cols];
    for m in 0..mv.channels {
        let v = mv.channel(m);
        let lines = match model {
            LineModel::Exact => reference::exact(&v, p),
            LineModel::Trilinear => reference::trilinear(&v, p),
        };
        for (o, l) in out.iter_mut().zip(lines) {
            o[m] = l;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Source;
    use crate::physics::materials::{DensityModel, from_thresholds};
    use crate::volume::{Units, Volume};

    /// Parallel rays along +x through a volume with voxel (0,0,0) at the origin: one pixel per
    /// (y, z) voxel centre.
    fn along_x(dims: [usize; 3]) -> Projection {
        Projection {
            rows: dims[2],
            cols: dims[1],
            source: Source::Direction([1.0, 0.0, 0.0]),
            pixel00_in_world: [100.0, 0.0, 0.0],
            col_step_in_world: [0.0, 1.0, 0.0],
            row_step_in_world: [0.0, 0.0, 1.0],
        }
    }

    /// A 3-material phantom along x: a bone voxel contributes its density times its 1 mm chord
    /// to channel 2 only, and the channels add up to the integral of the total density.
    #[test]
    fn channels_split_the_total_density_integral() {
        let dims = [6, 3, 2];
        let hu: Vec<f32> = (0..36)
            .map(|i| [-1000.0, 40.0, 1200.0, -850.0, 0.0, 700.0][i % 6])
            .collect();
        let vol = Volume::new(
            dims,
            [1.0; 3],
            [0.0; 3],
            Volume::identity_direction(),
            Units::Hounsfield,
            hu,
        )
        .unwrap();
        let d = DensityModel::schneider();
        let mv = from_thresholds(&vol, &[-800.0, 350.0], &d).unwrap();
        let p = along_x(dims);
        let lines = line_integrals(&mv, &p, LineModel::Exact);
        let rho = |h: f64| d.density(h);
        for l in &lines {
            assert!((l[0] - rho(-1000.0) - rho(-850.0)).abs() < 1e-6, "{l:?}");
            assert!((l[1] - rho(40.0) - rho(0.0)).abs() < 1e-6, "{l:?}");
            assert!((l[2] - rho(1200.0) - rho(700.0)).abs() < 1e-6, "{l:?}");
            assert_eq!(l[3], 0.0);
        }
        // Trilinear: the sum of channels is the trilinear integral of the total density, since
        // interpolation is linear in the voxel values.
        let total = Volume {
            data: mv
                .data
                .iter()
                .map(|v| v.iter().sum())
                .collect::<Vec<f32>>()
                .into(),
            ..mv.channel(0)
        };
        let tri = line_integrals(&mv, &p, LineModel::Trilinear);
        for (l, t) in tri.iter().zip(reference::trilinear(&total, &p)) {
            let sum: f64 = l.iter().sum();
            assert!((sum - t).abs() < 1e-9 * t.max(1.0), "{sum} vs {t}");
        }
    }
}
