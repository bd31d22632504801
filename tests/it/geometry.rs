//! Geometry: plastimatch's conventions, a point marker landing where the projection predicts
//! at every angle of a sweep, the parallel limit, cameras and 3x4 matrices, volume poses, and
//! direction cosines (a rotated or flipped grid renders exactly like its identity twin).

use crate::common::*;

use std::sync::Arc;

use drr::geometry::{ConeBeam, Pose, Projection, Source, norm, sub};
use drr::{Renderer, Volume};

fn exact() -> String {
    march_graph("Exact", 1.0, 1, "Buffer")
}

/// Intensity-weighted centroid (row, col) of an image.
fn centroid(img: &drr::Image) -> (f64, f64) {
    let (mut w, mut r, mut c) = (0.0, 0.0, 0.0);
    for (i, &v) in img.data.iter().enumerate() {
        let v = v as f64;
        w += v;
        r += v * (i / img.cols) as f64;
        c += v * (i % img.cols) as f64;
    }
    (r / w, c / w)
}

#[test]
fn conventions_match_plastimatch() {
    // Gantry 0: source on the patient's left (+x), columns towards posterior (+y), row 0 at the
    // superior (+z) edge; 90 degrees: source anterior (-y), columns towards the left (+x).
    let p0 = ConeBeam::default().projection();
    assert_eq!(p0.source, Source::Point([1000.0, 0.0, 0.0]));
    assert!(p0.col_step_in_world[1] > 0.0 && p0.row_step_in_world[2] < 0.0);
    let p90 = ConeBeam {
        gantry_angle_deg: 90.0,
        ..ConeBeam::default()
    }
    .projection();
    let Source::Point(s) = p90.source else {
        panic!()
    };
    assert!((s[0]).abs() < 1e-9 && (s[1] + 1000.0).abs() < 1e-9);
    assert!(p90.col_step_in_world[0] > 0.0);
    // The detector centre is SID from the source; the default image centre is the middle pixel.
    let centre = p0.pixel_centre(255.5, 255.5);
    assert!((norm(sub(centre, [1000.0, 0.0, 0.0])) - 1500.0).abs() < 1e-9);
    // Pixel pitch is detector size / pixels: 600 mm / 512.
    assert!((norm(p0.col_step_in_world) - 600.0 / 512.0).abs() < 1e-12);
}

fn marker() -> (Arc<Volume>, [f64; 3]) {
    let at = (20usize, 12usize, 25usize);
    let vol = volume(
        [33, 33, 33],
        [1.0, 1.0, 1.0],
        [-16.0, -16.0, -16.0],
        move |x, y, z| if (x, y, z) == at { 1.0 } else { 0.0 },
    );
    (vol, [4.0, -4.0, 9.0])
}

#[test]
fn a_point_marker_lands_where_the_geometry_predicts_at_every_angle() {
    let (vol, world) = marker();
    let exec = sim(1);
    let graph = Arc::new(drr::parse_graph("exact", &exact()).unwrap());
    let mut r = Renderer::new(&exec, graph, vol, [96, 112]).unwrap();
    for i in 0..36 {
        let view = ConeBeam {
            sad_mm: 300.0,
            sid_mm: 500.0,
            dim: [96, 112],
            detector_size_mm: [48.0, 56.0],
            gantry_angle_deg: i as f64 * 10.0,
            image_center_px: Some([40.3, 60.7]),
            ..ConeBeam::default()
        };
        let p = view.projection();
        let img = r.render(&p).unwrap();
        let (pr, pc) = p.project(world).unwrap();
        let (cr, cc) = centroid(&img);
        // Every pixel sees exactly the chord of its ray through the marker's cell, so the lit
        // pixels are exactly those whose rays cross it.
        let vol = r.volume().clone();
        let chords =
            drr::reference::box_chords(&p, &vol, world.map(|v| v - 0.5), world.map(|v| v + 0.5));
        assert!(chords.iter().filter(|&&c| c > 0.0).count() >= 4);
        // (Within 1e-4 of the 1 mm cell: rays that clip an edge of the cell see its faces at a
        // shallow angle, which multiplies float rounding; see tests/it/exact.rs.)
        for (v, c) in img.data.iter().zip(&chords) {
            assert!(
                (*v as f64 - c).abs() < 1e-4,
                "angle {}: pixel {v}, chord {c}",
                i * 10
            );
        }
        // The blob is the 1 mm cell magnified ~1.7x onto 0.5 mm pixels (about 3 across): its
        // centroid is that of the pixels it covers, within half a pixel of the projected centre.
        assert!(
            (cr - pr).abs() < 0.5 && (cc - pc).abs() < 0.5,
            "angle {}: centroid ({cr:.2}, {cc:.2}), predicted ({pr:.2}, {pc:.2})",
            i * 10
        );
        // And the sidecar's 3x4 matrix predicts the same pixel.
        let m = p.matrix().unwrap();
        let h: Vec<f64> = (0..3)
            .map(|k| m[k][0] * world[0] + m[k][1] * world[1] + m[k][2] * world[2] + m[k][3])
            .collect();
        assert!((h[0] / h[2] - pc).abs() < 1e-9 && (h[1] / h[2] - pr).abs() < 1e-9);
    }
}

#[test]
fn a_distant_source_tends_to_the_parallel_beam() {
    // Off the pixel lattice, so no ray runs inside a plane of cell faces (where a ray's cell is
    // a matter of rounding and a nearly parallel ray's crossing is ill-conditioned).
    let vol = volume(
        [15, 11, 9],
        [1.2, 1.0, 1.5],
        [-8.0, -5.07, -6.13],
        |x, y, z| ((x + 2 * y + 3 * z) % 7) as f32 * 0.05 + 0.1,
    );
    let exec = sim(1);
    let base = ConeBeam {
        dim: [20, 24],
        detector_size_mm: [30.0, 36.0],
        gantry_angle_deg: 25.0,
        ..ConeBeam::default()
    };
    let parallel = render(
        &exec,
        &exact(),
        &vol,
        &ConeBeam {
            parallel: true,
            ..base.clone()
        }
        .projection(),
    );
    let mut last = f32::INFINITY;
    for sad in [1e3, 1e4, 1e5, 1e6] {
        // Keep the magnification at 1: the detector right behind the volume.
        let cone = ConeBeam {
            sad_mm: sad,
            sid_mm: sad + 40.0,
            detector_size_mm: [30.0 * (sad + 40.0) / sad, 36.0 * (sad + 40.0) / sad],
            ..base.clone()
        };
        let img = render(&exec, &exact(), &vol, &cone.projection());
        let d = max_abs_diff(&img, &parallel);
        assert!(d < last, "SAD {sad}: difference {d} did not shrink");
        last = d;
    }
    assert!(
        last < 1e-3 * parallel.max(),
        "at SAD 1e6 the cone beam differs from parallel by {last}"
    );
}

#[test]
fn a_camera_and_a_matrix_describe_the_same_view_as_the_cone_beam() {
    let view = ConeBeam {
        sad_mm: 700.0,
        sid_mm: 1100.0,
        dim: [30, 40],
        detector_size_mm: [150.0, 200.0],
        gantry_angle_deg: 37.0,
        isocenter_mm: [3.0, -2.0, 5.0],
        image_center_px: Some([14.0, 21.5]),
        ..ConeBeam::default()
    };
    let p = view.projection();
    let Source::Point(c) = p.source else { panic!() };
    // The camera whose axes are the detector's: x along columns, y along rows, z towards it.
    let u = drr::geometry::normalize(p.col_step_in_world);
    let v = drr::geometry::normalize(p.row_step_in_world);
    let z = drr::geometry::cross(u, v);
    let r = [u, v, z];
    let t = [0, 1, 2].map(|k| -drr::geometry::dot(r[k], c));
    let (ps_c, ps_r) = (200.0 / 40.0, 150.0 / 30.0);
    let k = [
        [1100.0 / ps_c, 0.0, 21.5],
        [0.0, 1100.0 / ps_r, 14.0],
        [0.0, 0.0, 1.0],
    ];
    let cam = Projection::from_camera(k, r, t, 30, 40, 1100.0).unwrap();
    let close = |a: [f64; 3], b: [f64; 3]| norm(sub(a, b)) < 1e-9;
    assert!(
        close(cam.pixel00_in_world, p.pixel00_in_world)
            && close(cam.col_step_in_world, p.col_step_in_world)
            && close(cam.row_step_in_world, p.row_step_in_world)
    );
    // The 3x4 matrix, also negated, gives the view back.
    let m = p.matrix().unwrap();
    for sign in [1.0, -1.0] {
        let q =
            Projection::from_matrix(m.map(|row| row.map(|x| x * sign)), 30, 40, 1100.0).unwrap();
        assert!(
            close(q.pixel00_in_world, p.pixel00_in_world)
                && close(q.col_step_in_world, p.col_step_in_world),
            "sign {sign}"
        );
    }
}

/// The x-flipped, y/z-swapped twin of `v`: other voxel order, other direction matrix, the same
/// voxel at every world point.
fn twin(v: &Volume) -> Volume {
    let [nx, ny, nz] = v.dims;
    // Twin index (i, j, k) = original voxel (nx - 1 - i, k, j).
    let dims = [nx, nz, ny];
    let mut data = Vec::with_capacity(v.voxel_count());
    for k in 0..ny {
        for j in 0..nz {
            for i in 0..nx {
                data.push(v.at(nx - 1 - i, k, j));
            }
        }
    }
    let w = v.world_from_index();
    let origin = w.apply([(nx - 1) as f64, 0.0, 0.0]);
    // Columns: world directions of the twin's index axes.
    let direction = [[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]];
    Volume::new(
        dims,
        [v.spacing_mm[0], v.spacing_mm[2], v.spacing_mm[1]],
        origin,
        direction,
        v.units,
        data,
    )
    .unwrap()
}

#[test]
fn a_volume_with_direction_cosines_renders_like_its_identity_twin() {
    let v = volume(
        [17, 13, 11],
        [1.1, 0.8, 1.7],
        [-9.0, -4.0, -8.0],
        |x, y, z| ((x * 5 + y * 3 + z * 7) % 9) as f32 * 0.03 + 0.01,
    );
    let t = Arc::new(twin(&v));
    // The twin really is the same object: voxel (3, 4, 5) of v sits at twin (13, 5, 4).
    let p_world = v.world_from_index().apply([3.0, 4.0, 5.0]);
    let q = t.index_from_world().apply(p_world);
    assert!(norm(sub(q, [13.0, 5.0, 4.0])) < 1e-9);
    let exec = sim(1);
    for angle in [0.0, 40.0, 135.0] {
        let p = ConeBeam {
            sad_mm: 200.0,
            sid_mm: 350.0,
            dim: [24, 28],
            detector_size_mm: [60.0, 70.0],
            gantry_angle_deg: angle,
            ..ConeBeam::default()
        }
        .projection();
        for g in [exact(), march_graph("Trilinear", 0.3, 2, "Buffer")] {
            let a = render(&exec, &g, &v, &p);
            let b = render(&exec, &g, &t, &p);
            assert!(a.max() > 0.1, "the view must see the volume");
            assert!(
                max_abs_diff(&a, &b) <= 1e-5 * a.max(),
                "angle {angle}: difference {}",
                max_abs_diff(&a, &b)
            );
        }
    }
}

#[test]
fn a_pose_moves_the_volume_not_the_bricks() {
    let v = volume(
        [17, 13, 11],
        [1.1, 0.8, 1.7],
        [-9.0, -4.0, -8.0],
        |x, y, z| ((x * 5 + y * 3 + z * 7) % 9) as f32 * 0.03 + 0.01,
    );
    let exec = sim(1);
    let p = ConeBeam {
        sad_mm: 200.0,
        sid_mm: 350.0,
        dim: [24, 28],
        detector_size_mm: [60.0, 70.0],
        gantry_angle_deg: 20.0,
        ..ConeBeam::default()
    }
    .projection();
    let mut r = Renderer::new(
        &exec,
        Arc::new(drr::parse_graph("exact", &exact()).unwrap()),
        v.clone(),
        [24, 28],
    )
    .unwrap();
    let uploads = r.session().setup_records.len();
    // A translation equals a volume whose origin moved.
    let shift = [3.0, -2.5, 1.25];
    let posed = r
        .render_posed(
            &p,
            &Pose {
                translation_mm: shift,
                ..Pose::default()
            },
        )
        .unwrap();
    let moved = Arc::new(Volume {
        origin_mm: [0, 1, 2].map(|k| v.origin_mm[k] + shift[k]),
        ..(*v).clone()
    });
    let expected = render(&exec, &exact(), &moved, &p);
    assert!(max_abs_diff(&posed, &expected) <= 1e-5 * expected.max());
    // A rotation by 90 degrees about x (about the volume centre) equals the rotated twin.
    let rot = r
        .render_posed(
            &p,
            &Pose {
                rotation_deg: [90.0, 0.0, 0.0],
                ..Pose::default()
            },
        )
        .unwrap();
    let c = v.centre_mm();
    let w = v.world_from_index();
    // Rx(90): (x, y, z) -> (x, -z, y) about c: the index axes turn with the volume.
    let turn = |d: [f64; 3]| [d[0], -d[2], d[1]];
    let cols = [0, 1, 2].map(|k| drr::geometry::normalize(turn([w.m[0][k], w.m[1][k], w.m[2][k]])));
    let o = sub(v.origin_mm, c);
    let origin = [c[0] + turn(o)[0], c[1] + turn(o)[1], c[2] + turn(o)[2]];
    let direction = [
        [cols[0][0], cols[1][0], cols[2][0]],
        [cols[0][1], cols[1][1], cols[2][1]],
        [cols[0][2], cols[1][2], cols[2][2]],
    ];
    let rotated = Arc::new(
        Volume::new(
            v.dims,
            v.spacing_mm,
            origin,
            direction,
            v.units,
            v.data.to_vec(),
        )
        .unwrap(),
    );
    let expected = render(&exec, &exact(), &rotated, &p);
    assert!(expected.max() > 0.1);
    assert!(
        max_abs_diff(&rot, &expected) <= 1e-5 * expected.max(),
        "difference {}",
        max_abs_diff(&rot, &expected)
    );
    // Neither pose re-ran the setup (the uploads).
    assert_eq!(r.session().setup_records.len(), uploads);
}

#[test]
fn degenerate_views_are_refused() {
    let exec = sim(1);
    let (vol, _) = marker();
    let mut r = Renderer::new(
        &exec,
        Arc::new(drr::parse_graph("exact", &exact()).unwrap()),
        vol,
        [8, 8],
    )
    .unwrap();
    let mut p = ConeBeam {
        dim: [8, 8],
        ..ConeBeam::default()
    }
    .projection();
    p.col_step_in_world = p.row_step_in_world;
    assert!(r.render(&p).is_err());
    let p = ConeBeam {
        dim: [8, 8],
        ..ConeBeam::default()
    }
    .projection();
    let mut q = p;
    q.pixel00_in_world[0] = f64::NAN;
    assert!(r.render(&q).is_err());
    assert!(
        ConeBeam {
            vup: [1.0, 0.0, 0.0],
            ..ConeBeam::default()
        }
        .validate()
        .is_err()
    );
    assert!(
        ConeBeam {
            sad_mm: 0.0,
            ..ConeBeam::default()
        }
        .validate()
        .is_err()
    );
    assert!(Projection::from_matrix([[0.0; 4]; 3], 4, 4, 100.0).is_err());
}
