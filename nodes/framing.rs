//! How a view frames the volume: whether its rays reach the volume at all, and how much of the
//! volume's shadow lands on the detector. A wrong isocentre or a detector between the source and
//! the patient gives a black image and nothing else to go by; these checks say why, before
//! anything is rendered. They are plain geometry (no voxels are read), so the command line, the
//! viewer and the Python bindings share them.

use crate::geometry::{Affine, Projection, Source, Vec3, dot, normalize, scale, sub};
use crate::volume::Grid;

/// What a view's geometry does to the volume, when it is worth telling the user.
#[derive(Clone, Debug, PartialEq)]
pub enum ViewWarning {
    /// Every corner of the volume lies behind the source: no ray reaches it.
    BehindSource,
    /// The whole volume lies farther from the source than the detector: the rays end at the
    /// detector before they reach it (a detector between the source and the patient).
    BeyondDetector {
        /// Depth (along the central ray, from the source) of the volume's nearest corner, mm.
        volume_from_mm: f64,
        /// Depth of the detector plane, mm.
        detector_at_mm: f64,
    },
    /// The volume's shadow falls entirely off the detector.
    OffDetector {
        /// The shadow's bounding box in pixels: rows and columns (fractional, may be negative).
        rows: [f64; 2],
        cols: [f64; 2],
        detector: [usize; 2],
    },
    /// The source lies inside the volume: rays start in the patient.
    SourceInside,
    /// The detector plane cuts through the volume: what lies beyond it is not rendered.
    DetectorCutsVolume {
        /// Depth of the volume's farthest corner, mm.
        volume_to_mm: f64,
        detector_at_mm: f64,
    },
    /// Less than half of the volume's projected bounding box lands on the detector.
    PartlyOnDetector {
        /// The fraction that does, in [0, 0.5).
        fraction: f64,
    },
}

impl ViewWarning {
    /// Whether the view's image is empty: no ray from the source to the detector crosses the
    /// volume.
    pub fn is_blank(&self) -> bool {
        matches!(
            self,
            ViewWarning::BehindSource
                | ViewWarning::BeyondDetector { .. }
                | ViewWarning::OffDetector { .. }
        )
    }

    /// Whether the image is wrong rather than merely cropped: blank, a source in the volume, or
    /// a detector that cuts the volume. (`drr render --strict` refuses these.)
    pub fn is_serious(&self) -> bool {
        !matches!(self, ViewWarning::PartlyOnDetector { .. })
    }
}

impl std::fmt::Display for ViewWarning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ViewWarning::BehindSource => {
                write!(f, "the volume is behind the source: the image is empty")
            }
            ViewWarning::BeyondDetector {
                volume_from_mm,
                detector_at_mm,
            } => write!(
                f,
                "the detector is between the source and the volume (the detector is \
                 {detector_at_mm:.0} mm from the source, the volume starts at \
                 {volume_from_mm:.0} mm): the image is empty"
            ),
            ViewWarning::OffDetector {
                rows,
                cols,
                detector,
            } => write!(
                f,
                "the volume's shadow misses the {}x{} detector (it falls on rows {:.0}..{:.0}, \
                 columns {:.0}..{:.0}): the image is empty",
                detector[0], detector[1], rows[0], rows[1], cols[0], cols[1]
            ),
            ViewWarning::SourceInside => write!(f, "the source is inside the volume"),
            ViewWarning::DetectorCutsVolume {
                volume_to_mm,
                detector_at_mm,
            } => write!(
                f,
                "the detector cuts through the volume ({detector_at_mm:.0} mm from the source, \
                 the volume reaches {volume_to_mm:.0} mm): what lies beyond it is not rendered"
            ),
            ViewWarning::PartlyOnDetector { fraction } => write!(
                f,
                "only {:.0}% of the volume's projected bounding box lands on the detector",
                100.0 * fraction
            ),
        }
    }
}

/// The eight outer corners of the grid's voxels (index -1/2 and n - 1/2 on each axis), in the
/// world after `world_from_volume` (the pose).
pub fn corners_in_world(grid: &Grid, world_from_volume: &Affine) -> [Vec3; 8] {
    let world_from_index = grid.world_from_index().then(world_from_volume);
    std::array::from_fn(|k| {
        let i = [0, 1, 2].map(|a| {
            if (k >> a) & 1 == 0 {
                -0.5
            } else {
                grid.dims[a] as f64 - 0.5
            }
        });
        world_from_index.apply(i)
    })
}

/// Checks how `view` frames the volume on `grid` placed by `world_from_volume`: at most one
/// reason the image is empty, else whichever of a source inside, a detector cutting the volume
/// and a shadow mostly off the detector apply.
pub fn check_view(view: &Projection, grid: &Grid, world_from_volume: &Affine) -> Vec<ViewWarning> {
    let corners = corners_in_world(grid, world_from_volume);
    // Depth along the rays: from the source for a cone beam, along the ray direction from the
    // world origin for a parallel beam (whose rays start far enough back to cross the volume).
    let (origin, axis) = match view.source {
        Source::Point(s) => (s, scale(view.normal(), -1.0)),
        Source::Direction(d) => ([0.0; 3], normalize(d)),
    };
    let depth = |x: Vec3| dot(sub(x, origin), axis);
    let detector_at_mm = depth(view.pixel00_in_world);
    let near = corners
        .iter()
        .map(|&c| depth(c))
        .fold(f64::INFINITY, f64::min);
    let far = corners
        .iter()
        .map(|&c| depth(c))
        .fold(f64::NEG_INFINITY, f64::max);
    let mut out = Vec::new();
    let cone = matches!(view.source, Source::Point(_));
    let source_inside = match view.source {
        Source::Point(s) => inside(grid, world_from_volume, s),
        Source::Direction(_) => false,
    };
    if source_inside {
        out.push(ViewWarning::SourceInside);
    } else if cone && far <= 0.0 {
        return vec![ViewWarning::BehindSource];
    }
    if near >= detector_at_mm {
        return vec![ViewWarning::BeyondDetector {
            volume_from_mm: near,
            detector_at_mm,
        }];
    }
    if far > detector_at_mm {
        out.push(ViewWarning::DetectorCutsVolume {
            volume_to_mm: far,
            detector_at_mm,
        });
    }
    // The shadow: where the corners project. With corners behind (or level with) a point
    // source it is unbounded, and some of it lands on the detector whenever the volume
    // reaches in front of the source; no fraction is computed then.
    if cone && near <= 1e-9 {
        return out;
    }
    let projected: Option<Vec<(f64, f64)>> = corners.iter().map(|&c| view.project(c)).collect();
    let Some(projected) = projected else {
        return out;
    };
    let span = |f: fn(&(f64, f64)) -> f64| {
        let v = projected.iter().map(f);
        let lo = v.clone().fold(f64::INFINITY, f64::min);
        [lo, v.fold(f64::NEG_INFINITY, f64::max)]
    };
    let rows = span(|p| p.0);
    let cols = span(|p| p.1);
    // Pixel (r, c) covers [r - 1/2, r + 1/2] x [c - 1/2, c + 1/2].
    let overlap = |[lo, hi]: [f64; 2], n: usize| (hi.min(n as f64 - 0.5) - lo.max(-0.5)).max(0.0);
    let on = overlap(rows, view.rows) * overlap(cols, view.cols);
    if on <= 0.0 {
        out.push(ViewWarning::OffDetector {
            rows,
            cols,
            detector: [view.rows, view.cols],
        });
        return out;
    }
    // A shadow thinner than a pixel counts as a pixel wide, so an edge-on slab is not "0%".
    let area = (rows[1] - rows[0]).max(1.0) * (cols[1] - cols[0]).max(1.0);
    let fraction = (on / area).min(1.0);
    if fraction < 0.5 {
        out.push(ViewWarning::PartlyOnDetector { fraction });
    }
    out
}

/// Whether world point `p` lies inside the grid's voxels.
fn inside(grid: &Grid, world_from_volume: &Affine, p: Vec3) -> bool {
    let Some(index_from_world) = grid.world_from_index().then(world_from_volume).inverse() else {
        return false;
    };
    let i = index_from_world.apply(p);
    (0..3).all(|a| i[a] > -0.5 && i[a] < grid.dims[a] as f64 - 0.5)
}

/// [`check_view`] for every view: (view index, warning), in view order.
pub fn check_views(
    views: &[Projection],
    grid: &Grid,
    world_from_volume: &Affine,
) -> Vec<(usize, ViewWarning)> {
    views
        .iter()
        .enumerate()
        .flat_map(|(i, v)| {
            check_view(v, grid, world_from_volume)
                .into_iter()
                .map(move |w| (i, w))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::ConeBeam;

    /// 200 mm cube of 2 mm voxels centred on `centre`.
    fn cube(centre: Vec3) -> Grid {
        Grid {
            dims: [100; 3],
            spacing_mm: [2.0; 3],
            origin_mm: centre.map(|c| c - 99.0),
            direction: crate::volume::Volume::identity_direction(),
        }
    }

    fn check(cone: ConeBeam, grid: &Grid) -> Vec<ViewWarning> {
        check_view(&cone.projection(), grid, &Affine::IDENTITY)
    }

    #[test]
    fn a_centred_volume_is_framed() {
        assert_eq!(check(ConeBeam::default(), &cube([0.0; 3])), vec![]);
        let parallel = ConeBeam {
            parallel: true,
            ..ConeBeam::default()
        };
        assert_eq!(check(parallel, &cube([0.0; 3])), vec![]);
    }

    #[test]
    fn a_volume_far_below_the_isocentre_is_partly_framed_then_missed() {
        // 600 mm detector at 1.5x magnification: +-200 mm at the isocentre. A cube centred at
        // z = -250 mm spans z -350..-150 mm; its shadow spans -205..-583 mm on a detector that
        // ends at -300 mm: a quarter of it lands.
        let w = check(ConeBeam::default(), &cube([0.0, 0.0, -250.0]));
        match w.as_slice() {
            [ViewWarning::PartlyOnDetector { fraction }] => {
                assert!(*fraction > 0.0 && *fraction < 0.5, "{fraction}")
            }
            other => panic!("{other:?}"),
        }
        let w = check(ConeBeam::default(), &cube([0.0, 0.0, -5000.0]));
        assert!(
            matches!(w.as_slice(), [ViewWarning::OffDetector { .. }]),
            "{w:?}"
        );
        assert!(w[0].is_blank() && w[0].to_string().contains("misses"));
    }

    #[test]
    fn a_detector_between_source_and_volume_is_named() {
        // --sad 1500 --sid 1000: the detector sits 500 mm in front of the isocentre, the cube
        // reaches 100 mm (173 mm at its corners) towards the source.
        let cone = ConeBeam {
            sad_mm: 1500.0,
            sid_mm: 1000.0,
            ..ConeBeam::default()
        };
        let w = check(cone, &cube([0.0; 3]));
        match w.as_slice() {
            [
                ViewWarning::BeyondDetector {
                    volume_from_mm,
                    detector_at_mm,
                },
            ] => {
                assert!((detector_at_mm - 1000.0).abs() < 1e-6);
                assert!((volume_from_mm - 1400.0).abs() < 1e-6, "{volume_from_mm}");
            }
            other => panic!("{other:?}"),
        }
        assert!(w[0].is_blank());
        // A detector through the middle of the volume cuts it.
        let cone = ConeBeam {
            sad_mm: 1000.0,
            sid_mm: 1050.0,
            ..ConeBeam::default()
        };
        let w = check(cone, &cube([0.0; 3]));
        assert!(
            matches!(w.as_slice(), [ViewWarning::DetectorCutsVolume { .. }]),
            "{w:?}"
        );
        assert!(w[0].is_serious() && !w[0].is_blank());
    }

    #[test]
    fn a_source_inside_or_behind_is_named() {
        let inside = ConeBeam {
            sad_mm: 50.0,
            sid_mm: 400.0,
            ..ConeBeam::default()
        };
        let w = check(inside, &cube([0.0; 3]));
        assert_eq!(w.first(), Some(&ViewWarning::SourceInside), "{w:?}");
        // Isocentre 2 m from the volume, on the far side of the source: the volume is behind
        // the source.
        let behind = ConeBeam {
            isocenter_mm: [-2000.0, 0.0, 0.0],
            ..ConeBeam::default()
        };
        assert_eq!(
            check(behind, &cube([0.0; 3])),
            vec![ViewWarning::BehindSource]
        );
    }

    #[test]
    fn the_pose_moves_the_volume_that_is_checked() {
        let grid = cube([0.0; 3]);
        let away = Affine {
            t: [0.0, 0.0, 5000.0],
            ..Affine::IDENTITY
        };
        let w = check_view(&ConeBeam::default().projection(), &grid, &away);
        assert!(w.iter().any(ViewWarning::is_blank), "{w:?}");
    }
}
