//! Target registration error: how far points of the body end up from where the true pose puts
//! them, in 3D and as seen through a view.

use rand::{Rng, SeedableRng};

use crate::geometry::{Pose, Projection, Source, Vec3, add, dot, norm, scale, sub};
use crate::volume::Volume;

/// `count` points inside the body, in the volume's own world frame (as scanned): centres of
/// voxels above `threshold` (in the volume's units: HU -300 keeps soft tissue and bone, not
/// air or lung), drawn at random with `seed`, jittered within their voxel. Fewer if the body
/// has fewer voxels; none if nothing is above the threshold.
pub fn body_points(volume: &Volume, count: usize, threshold: f32, seed: u64) -> Vec<Vec3> {
    // Two passes, so a clinical CT (tens of millions of voxels) needs no index list: count the
    // body's voxels, draw ranks among them, then walk the volume once to find those ranks.
    let inside = volume.data.iter().filter(|v| **v > threshold).count();
    if inside == 0 {
        return Vec::new();
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut ranks: Vec<usize> = (0..count.min(inside))
        .map(|_| rng.random_range(0..inside))
        .collect();
    ranks.sort_unstable();
    let [nx, ny, _] = volume.dims;
    let w = volume.world_from_index();
    let mut points = Vec::with_capacity(ranks.len());
    let mut next = ranks.iter().peekable();
    let body = (0..volume.data.len()).filter(|&i| volume.data[i] > threshold);
    for (rank, i) in body.enumerate() {
        while next.peek() == Some(&&rank) {
            next.next();
            let idx = [i % nx, i / nx % ny, i / (nx * ny)];
            let jitter: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() - 0.5);
            points.push(w.apply([0, 1, 2].map(|k| idx[k] as f64 + jitter[k])));
        }
        if next.peek().is_none() {
            break;
        }
    }
    points
}

/// Mean 3D distance (mm) between the points moved by `truth` and by `found` (rotations about
/// `volume_centre_mm` unless the poses say otherwise).
pub fn mtre_3d(points: &[Vec3], truth: &Pose, found: &Pose, volume_centre_mm: Vec3) -> f64 {
    let (a, b) = (
        truth.world_from_volume(volume_centre_mm),
        found.world_from_volume(volume_centre_mm),
    );
    let n = points.len().max(1) as f64;
    points
        .iter()
        .map(|&p| norm(sub(a.apply(p), b.apply(p))))
        .sum::<f64>()
        / n
}

/// DiffPose's projected mTRE: the points moved by each pose and projected through the view,
/// their mean distance on the detector (mm), divided by the magnification at the isocentre
/// (the volume centre under the true pose) so it reads in millimetres at the patient. A
/// single view cannot see motion along its rays; this is the error it can see. None when a
/// point falls behind the source.
pub fn mtre_projected(
    points: &[Vec3],
    truth: &Pose,
    found: &Pose,
    volume_centre_mm: Vec3,
    view: &Projection,
) -> Option<f64> {
    let (a, b) = (
        truth.world_from_volume(volume_centre_mm),
        found.world_from_volume(volume_centre_mm),
    );
    let magnification = match view.source {
        Source::Point(s) => {
            let n = view.normal();
            let to_detector = dot(sub(s, view.pixel00_in_world), n);
            let to_iso = dot(sub(s, a.apply(volume_centre_mm)), n);
            to_detector / to_iso
        }
        Source::Direction(_) => 1.0,
    };
    let mut sum = 0.0;
    for &p in points {
        let (r0, c0) = view.project(a.apply(p))?;
        let (r1, c1) = view.project(b.apply(p))?;
        let on_detector = add(
            scale(view.col_step_in_world, c1 - c0),
            scale(view.row_step_in_world, r1 - r0),
        );
        sum += norm(on_detector);
    }
    Some(sum / points.len().max(1) as f64 / magnification)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::ConeBeam;

    #[test]
    fn mtre_of_known_motions() {
        let volume = crate::phantom::thorax([24, 24, 16]);
        let points = body_points(&volume, 500, -300.0, 3);
        assert_eq!(points.len(), 500);
        let c = volume.centre_mm();
        let truth = Pose::default();
        let shift = |t: Vec3| Pose {
            translation_mm: t,
            ..Pose::default()
        };
        // A translation moves every point by its length.
        assert!((mtre_3d(&points, &truth, &shift([3.0, 4.0, 0.0]), c) - 5.0).abs() < 1e-9);
        // A rotation by a about the centre moves a point at distance d by 2 d sin(a / 2).
        let rz = Pose {
            rotation_deg: [0.0, 0.0, 2.0],
            ..Pose::default()
        };
        let want = points
            .iter()
            .map(|p| {
                let d = (p[0] - c[0]).hypot(p[1] - c[1]);
                2.0 * d * (1f64.to_radians()).sin()
            })
            .sum::<f64>()
            / points.len() as f64;
        assert!((mtre_3d(&points, &truth, &rz, c) - want).abs() < 1e-9);

        // Gantry 0: the source on +x, rays along x. Depth (x) motion is invisible to the
        // parallel view; in-plane motion reads as itself at the isocentre in a cone view.
        let cone = ConeBeam::default().projection();
        let parallel = ConeBeam {
            parallel: true,
            ..ConeBeam::default()
        }
        .projection();
        let depth = shift([10.0, 0.0, 0.0]);
        assert!(mtre_projected(&points, &truth, &depth, c, &parallel).unwrap() < 1e-9);
        let inplane = shift([0.0, 2.0, 1.5]);
        let got = mtre_projected(&points, &truth, &inplane, c, &cone).unwrap();
        // Points off the isocentre plane magnify a little more or less: within 10%.
        assert!((got - 2.5).abs() < 0.25, "{got}");
        assert!(
            (mtre_projected(&points, &truth, &inplane, c, &parallel).unwrap() - 2.5).abs() < 1e-9
        );
    }
}
