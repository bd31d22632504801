//! The exact model (radiological path through piecewise-constant voxels) against analytic
//! chords and an independent float64 Siddon reference (nodes/reference.rs), on the CPU reference
//! and OpenCL, whole and in bricks: axis-parallel rays, rays through voxel corners and along
//! the planes between bricks.
//!
//! Tolerance: the walk runs in f32 in coordinates relative to the volume centre, with each ray
//! anchored on a virtual detector through the centre (computed in f64), so positions carry
//! about 1e-6 voxel of rounding. A chord is then within 1e-5 of its length, except where a ray
//! leaves through a face at a shallow angle: there the exit point moves by the rounding divided
//! by the slope, so short grazing chords are held to 1e-5 of the box's smallest extent.

use crate::common::*;

use std::sync::Arc;

use drr::geometry::{ConeBeam, Projection};
use drr::reference;

fn exact_graph(bricks: usize) -> String {
    march_graph("Exact", 1.0, bricks, "Buffer")
}

/// Each pixel within 1e-5 of its expected value, or of `floor_mm` for shorter ones.
fn check_against(img: &drr::Image, expected: &[f64], floor_mm: f64, what: &str) {
    for (i, (&v, &e)) in img.data.iter().zip(expected).enumerate() {
        let err = (v as f64 - e).abs();
        let ok = err <= 1e-5 * e.max(floor_mm);
        assert!(
            ok,
            "{what}: pixel {i} ({}, {}) = {v}, expected {e} (error {err})",
            i / img.cols,
            i % img.cols
        );
    }
}

fn boxes() -> Vec<(Arc<drr::Volume>, [f64; 3], [f64; 3])> {
    let cases = [
        ([13, 9, 7], [1.37, 0.61, 2.23], [-7.7, 3.1, -5.9]),
        ([5, 17, 11], [0.3, 0.9, 0.45], [100.25, -3.0, 40.0]),
    ];
    cases
        .iter()
        .map(|&(dims, s, o)| {
            let lo = [0, 1, 2].map(|k| o[k] - 0.5 * s[k]);
            let hi = [0, 1, 2].map(|k| o[k] + (dims[k] as f64 - 0.5) * s[k]);
            (volume(dims, s, o, |_, _, _| 1.0), lo, hi)
        })
        .collect()
}

/// Cone-beam views through the box centre from several directions, with detectors wide enough
/// to include edge, corner and grazing rays and rays that miss.
fn views_of(vol: &drr::Volume) -> Vec<Projection> {
    let c = vol.centre_mm();
    let mut out = Vec::new();
    for (angle, nrm) in [
        (0.0, None),
        (33.0, None),
        (90.0, None),
        (0.0, Some([0.4, -0.7, 0.6])),
        (0.0, Some([0.0, 0.0, 1.0])),
    ] {
        let vup = if nrm == Some([0.0, 0.0, 1.0]) {
            [0.0, 1.0, 0.0]
        } else {
            [0.0, 0.0, 1.0]
        };
        let size = 1.2 * vol.diagonal_mm() * 1.5;
        out.push(
            ConeBeam {
                sad_mm: 200.0,
                sid_mm: 300.0,
                dim: [29, 31],
                detector_size_mm: [size, size],
                isocenter_mm: c,
                gantry_angle_deg: angle,
                nrm,
                vup,
                ..ConeBeam::default()
            }
            .projection(),
        );
    }
    out
}

fn boxes_on<B: drr::engine::Backend>(exec: &drr::engine::Executor<B>) {
    for (vol, lo, hi) in boxes() {
        let smallest_extent = (0..3).map(|k| hi[k] - lo[k]).fold(f64::INFINITY, f64::min);
        for p in views_of(&vol) {
            let chords = reference::box_chords(&p, &vol, lo, hi);
            assert!(
                chords.iter().filter(|&&c| c > 0.0).count() > 5,
                "the view must see the box"
            );
            assert!(chords.contains(&0.0), "some rays must miss");
            for bricks in [1, 3] {
                let img = render(exec, &exact_graph(bricks), &vol, &p);
                check_against(
                    &img,
                    &chords,
                    smallest_extent,
                    &format!("box {:?}, {bricks} bricks", vol.dims),
                );
            }
        }
    }
}

#[test]
fn constant_boxes_give_exact_chords_cpu_reference() {
    boxes_on(&sim(1));
}

#[test]
fn constant_boxes_give_exact_chords_opencl() {
    if let Some(exec) = opencl_one() {
        boxes_on(&exec);
    }
}

/// Integer-valued voxels on a 1 mm grid at integer positions, so rays can be placed exactly on
/// cell boundaries and corners.
fn lattice() -> Arc<drr::Volume> {
    volume([8, 7, 6], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], |x, y, z| {
        ((x * 3 + y * 5 + z * 7) % 11) as f32 + 1.0
    })
}

/// Parallel rays along `dir`; the detector lattice passes through `through` (a point on the
/// central ray) with pitch 0.5 mm so rays fall on centres, cell faces and cell edges.
fn parallel_through(dir: [f64; 3], through: [f64; 3], u: [f64; 3], v: [f64; 3]) -> Projection {
    let far = [0, 1, 2].map(|k| through[k] + 40.0 * dir[k]);
    parallel(dir, far, u, v, 17, 19, 0.5)
}

fn special_rays() -> Vec<(&'static str, Projection)> {
    let s = 1.0 / 2f64.sqrt();
    vec![
        (
            "+x",
            parallel_through(
                [1.0, 0.0, 0.0],
                [3.5, 3.0, 2.5],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, -1.0],
            ),
        ),
        (
            "-y",
            parallel_through(
                [0.0, -1.0, 0.0],
                [3.5, 3.0, 2.5],
                [1.0, 0.0, 0.0],
                [0.0, 0.0, -1.0],
            ),
        ),
        (
            "+z",
            parallel_through(
                [0.0, 0.0, 1.0],
                [3.5, 3.0, 2.5],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
            ),
        ),
        // Diagonals through voxel corners (x + 0.5, y + 0.5 integer at once).
        (
            "xy diagonal",
            parallel_through([s, s, 0.0], [3.5, 3.5, 2.5], [-s, s, 0.0], [0.0, 0.0, -1.0]),
        ),
        (
            "space diagonal",
            parallel_through(
                [1.0 / 3f64.sqrt(); 3],
                [3.5, 3.5, 2.5],
                [-s, s, 0.0],
                [-0.408248290463863, -0.408248290463863, 0.816496580927726],
            ),
        ),
    ]
}

fn special_on<B: drr::engine::Backend>(exec: &drr::engine::Executor<B>, sampler: &str) {
    let vol = lattice();
    for (name, p) in special_rays() {
        let expected = reference::exact(&vol, &p);
        assert!(
            expected.iter().filter(|&&e| e > 0.0).count() > 20,
            "{name}: the view must cross the volume"
        );
        for bricks in [1, 2, 3] {
            for axis in ["X", "Y", "Z"] {
                let g = march_graph("Exact", 1.0, bricks, sampler)
                    .replace("Decompose(", &format!("Decompose(axis: {axis}, "));
                let img = render(exec, &g, &vol, &p);
                check_against(
                    &img,
                    &expected,
                    1.0,
                    &format!("{name} {sampler}, {bricks} bricks along {axis}"),
                );
            }
        }
    }
}

#[test]
fn axis_parallel_corner_and_seam_rays_are_exact_cpu_reference() {
    special_on(&sim(1), "Buffer");
}

#[test]
fn axis_parallel_corner_and_seam_rays_are_exact_opencl() {
    if let Some(exec) = opencl_one() {
        special_on(&exec, "Buffer");
        special_on(&exec, "Image");
    }
}

/// A ray lying exactly in the plane between two bricks counts the cells on the + side of the
/// plane once (cells are half-open, [i - 1/2, i + 1/2)), whichever way the volume is split.
#[test]
fn a_ray_in_the_plane_between_bricks_counts_once() {
    let vol = lattice();
    // Two bricks along y split 7 slices as 4 + 3 (rounded): the seam is the plane y = 3.5.
    let p = parallel(
        [1.0, 0.0, 0.0],
        [40.0, 3.5, 2.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        1,
        1,
        1.0,
    );
    let expected: f64 = (0..8).map(|x| vol.at(x, 4, 2) as f64).sum();
    let exec = sim(1);
    for bricks in [1, 2] {
        let g = exact_graph(bricks).replace("Decompose(", "Decompose(axis: Y, ");
        let v = render(&exec, &g, &vol, &p).at(0, 0) as f64;
        assert!(
            (v - expected).abs() < 1e-5,
            "{bricks} bricks: {v}, expected {expected}"
        );
    }
}

/// Random smooth volumes and views: exact mode equals the reference.
#[test]
fn random_views_match_the_float64_reference() {
    let vol = volume(
        [21, 16, 13],
        [0.8, 1.1, 1.6],
        [-8.0, -9.0, -10.0],
        |x, y, z| ((x * 7 + y * 3 + z * 13) % 10) as f32 * 0.1 + 0.05,
    );
    let exec = sim(1);
    for angle in [10.0, 100.0, 250.0] {
        let p = ConeBeam {
            sad_mm: 150.0,
            sid_mm: 260.0,
            dim: [23, 27],
            detector_size_mm: [60.0, 70.0],
            gantry_angle_deg: angle,
            ..ConeBeam::default()
        }
        .projection();
        let expected = reference::exact(&vol, &p);
        let img = render(&exec, &exact_graph(2), &vol, &p);
        let max = expected.iter().copied().fold(0.0, f64::max);
        for (&v, &e) in img.data.iter().zip(&expected) {
            assert!((v as f64 - e).abs() <= 1e-5 * max, "{v} vs {e}");
        }
    }
}

/// One voxel of 1/mm: a ray through it integrates to exactly its size.
#[test]
fn unit_impulse_is_exactly_one_voxel() {
    let vol = volume([5, 5, 5], [0.7, 0.7, 0.7], [-1.4, -1.4, -1.4], |x, y, z| {
        if (x, y, z) == (2, 2, 2) { 1.0 } else { 0.0 }
    });
    let p = parallel(
        [0.0, 0.0, 1.0],
        [0.0, 0.0, 30.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        1,
        1,
        1.0,
    );
    let v = render(&sim(1), &exact_graph(1), &vol, &p).at(0, 0);
    assert!((v - 0.7).abs() < 1e-6, "{v}");
}
