//! Analytic oracles: a unit impulse integrates to its voxel size, a constant box gives the
//! exact chord length, and the march converges to it as the step shrinks. Run on the CPU
//! reference (simulated backend) and on every OpenCL device.

use crate::common::*;

use drr::geometry::{Projection, Source};

/// One voxel of 1/mm at the world origin inside a 7^3 grid of 1 mm voxels.
fn impulse() -> std::sync::Arc<drr::Volume> {
    volume([7, 7, 7], [1.0, 1.0, 1.0], [-3.0, -3.0, -3.0], |x, y, z| {
        if (x, y, z) == (3, 3, 3) { 1.0 } else { 0.0 }
    })
}

fn check_impulse<B: drr::engine::Backend>(exec: &drr::engine::Executor<B>, sampler: &str) {
    let vol = impulse();
    // The ray along x through the voxel centre crosses the trilinear tent, whose 1D integral
    // is one voxel: 1 mm x 1/mm = 1. Midpoint sampling of a tent with three kinks errs by at
    // most dt^2/2 (dt in voxels): 5e-7 at dt = 1e-3.
    let p = parallel(
        [1.0, 0.0, 0.0],
        [20.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        1,
        1,
        1.0,
    );
    for model in ["Trilinear", "Nearest"] {
        let img = render(exec, &march_graph(model, 0.001, 1, sampler), &vol, &p);
        let v = img.at(0, 0);
        // Nearest: the cell [-0.5, 0.5) holds 1000 +- 1 samples of 1 um.
        let tol = if model == "Trilinear" { 2e-5 } else { 1.1e-3 };
        assert!(
            (v - 1.0).abs() < tol,
            "{model} {sampler}: unit impulse integrates to {v}"
        );
    }
}

#[test]
fn unit_impulse_integrates_to_one_cpu_reference() {
    check_impulse(&sim(1), "Buffer");
}

#[test]
fn unit_impulse_integrates_to_one_opencl() {
    if let Some(exec) = opencl() {
        check_impulse(&exec, "Buffer");
        check_impulse(&exec, "Image");
    }
}

/// Unit impulses in air, each the only one on its rows, columns and slices, set where the
/// occupied blocks (8 voxels, with a one-voxel apron on the high side) begin and end. Rays go
/// only where a brick's occupied blocks are: cutting one voxel, or half a cell, too many loses
/// an impulse. Along each axis through each impulse the line integral is one voxel.
const EDGE_IMPULSES: [[usize; 3]; 5] = [
    [9, 10, 11],
    [15, 17, 9],
    [16, 25, 23],
    [23, 9, 17],
    [31, 31, 25],
];

fn check_edge_impulses<B: drr::engine::Backend>(
    exec: &drr::engine::Executor<B>,
    sampler: &str,
    bricks: &[usize],
) {
    let vol = volume([40, 36, 30], [1.0; 3], [0.0; 3], |x, y, z| {
        if EDGE_IMPULSES.contains(&[x, y, z]) {
            1.0
        } else {
            0.0
        }
    });
    let axes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for model in ["Exact", "Trilinear", "Nearest"] {
        // Nearest: the cell holds 1000 +- 1 samples of 1 um (see check_impulse).
        let (step, tol) = match model {
            "Exact" => (1.0, 1e-5),
            "Trilinear" => (0.001, 2e-5),
            _ => (0.001, 1.1e-3),
        };
        for &per in bricks {
            let graph = std::sync::Arc::new(
                drr::parse_graph("edges", &march_graph(model, step, per, sampler)).unwrap(),
            );
            let mut r = drr::Renderer::new(exec, graph, vol.clone(), [1, 1]).unwrap();
            for at in EDGE_IMPULSES {
                for (a, dir) in axes.iter().enumerate() {
                    let (u, v) = (axes[(a + 1) % 3], axes[(a + 2) % 3]);
                    let mut centre = at.map(|i| i as f64);
                    centre[a] = 100.0;
                    let p = parallel(*dir, centre, u, v, 1, 1, 1.0);
                    let got = r.render(&p).unwrap().at(0, 0);
                    assert!(
                        (got - 1.0).abs() < tol,
                        "{model} {sampler}, {per} bricks: the impulse at {at:?} along axis {a} integrates to {got}"
                    );
                }
            }
        }
    }
}

#[test]
fn impulses_at_occupied_block_edges_integrate_to_one_cpu_reference() {
    check_edge_impulses(&sim(1), "Buffer", &[1, 2, 3]);
}

#[test]
fn impulses_at_occupied_block_edges_integrate_to_one_opencl() {
    if let Some(exec) = opencl() {
        check_edge_impulses(&exec, "Buffer", &[2]);
        check_edge_impulses(&exec, "Image", &[2]);
    }
}

/// The impulse's whole projection: summed over a fine parallel detector, times pixel area,
/// it is the voxel's volume integral (1 mm^3 x 1/mm = 1 mm^2). The 2D midpoint rule on the
/// separable tent errs by well under 1e-3 at 0.1 mm pixels.
#[test]
fn unit_impulse_projection_integrates_to_voxel_volume() {
    let vol = impulse();
    let exec = sim(1);
    let pitch = 0.1;
    let p = parallel(
        [1.0, 0.0, 0.0],
        [20.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        31,
        31,
        pitch,
    );
    let img = render(
        &exec,
        &march_graph("Trilinear", 0.01, 1, "Buffer"),
        &vol,
        &p,
    );
    let total: f64 = img.data.iter().map(|&v| v as f64).sum::<f64>() * pitch * pitch;
    assert!((total - 1.0).abs() < 1e-3, "projection integral {total}");
}

/// A box of 1/mm with anisotropic spacing and an off-grid origin.
fn boxed() -> (std::sync::Arc<drr::Volume>, [usize; 3], [f64; 3], [f64; 3]) {
    let dims = [12, 9, 7];
    let spacing = [1.3, 0.7, 2.1];
    let origin = [-5.17, 2.33, -4.05];
    (
        volume(dims, spacing, origin, |_, _, _| 1.0),
        dims,
        spacing,
        origin,
    )
}

/// A cone beam whose rays cross the box's two x faces: (projection, per-pixel exact chord
/// between the x-face planes, per-pixel flag "ray stays where y and z interpolate to 1").
fn box_view(
    dims: [usize; 3],
    spacing: [f64; 3],
    origin: [f64; 3],
) -> (Projection, Vec<f64>, Vec<bool>) {
    let centre = [0, 1, 2].map(|k| origin[k] + (dims[k] as f64 - 1.0) / 2.0 * spacing[k]);
    let source = [centre[0] - 400.0, centre[1] + 0.3, centre[2] - 0.2];
    let (rows, cols) = (9, 11);
    let pitch = 0.9;
    let det = [centre[0] + 300.0, centre[1], centre[2]];
    let p = Projection {
        rows,
        cols,
        source: Source::Point(source),
        pixel00_in_world: [det[0], det[1] - 5.0 * pitch, det[2] + 4.0 * pitch],
        col_step_in_world: [0.0, pitch, 0.0],
        row_step_in_world: [0.0, 0.0, -pitch],
    };
    let mut chord = Vec::new();
    let mut interior = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let q = p.pixel_centre(r as f64, c as f64);
            let d = [q[0] - source[0], q[1] - source[1], q[2] - source[2]];
            let at_x = |x: f64| {
                let t = (x - source[0]) / d[0];
                [
                    source[0] + t * d[0],
                    source[1] + t * d[1],
                    source[2] + t * d[2],
                ]
            };
            // The box's cells span [origin - s/2, origin + (n - 1/2) s].
            let a = at_x(origin[0] - 0.5 * spacing[0]);
            let b = at_x(origin[0] + (dims[0] as f64 - 0.5) * spacing[0]);
            chord.push(
                ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt(),
            );
            // Trilinear weights in y and z are exactly 1 between the first and last voxel
            // centres; check where the ray crosses the support in x ([-1, n] voxels).
            let ends = [
                at_x(origin[0] - spacing[0]),
                at_x(origin[0] + dims[0] as f64 * spacing[0]),
            ];
            let inside = ends.iter().all(|e| {
                (1..3).all(|k| {
                    e[k] >= origin[k] && e[k] <= origin[k] + (dims[k] as f64 - 1.0) * spacing[k]
                })
            });
            interior.push(inside);
        }
    }
    (p, chord, interior)
}

fn box_errors<B: drr::engine::Backend>(
    exec: &drr::engine::Executor<B>,
    step: f32,
    sampler: &str,
) -> f64 {
    let (vol, dims, spacing, origin) = boxed();
    let (p, chord, interior) = box_view(dims, spacing, origin);
    assert!(
        interior.iter().filter(|&&i| i).count() > 20,
        "test geometry must have interior rays"
    );
    let img = render(exec, &march_graph("Trilinear", step, 1, sampler), &vol, &p);
    img.data
        .iter()
        .zip(&chord)
        .zip(&interior)
        .filter(|(_, i)| **i)
        .map(|((v, c), _)| (*v as f64 - c).abs() / c)
        .fold(0.0, f64::max)
}

/// Trilinear interpolation of a constant box ramps from 0 to 1 over one voxel at each face;
/// a linear ramp integrates to half its length, so rays through the x faces see exactly the
/// chord between the face planes. The midpoint rule converges to it at order dt^2.
#[test]
fn constant_box_gives_exact_chord_and_converges_cpu_reference() {
    let exec = sim(1);
    let steps = [0.8f32, 0.4, 0.2, 0.1, 0.05];
    let errs: Vec<f64> = steps
        .iter()
        .map(|&s| box_errors(&exec, s, "Buffer"))
        .collect();
    // Kinks at x = -1, 0, n-1, n voxels with slope jumps of 1/voxel: the midpoint rule errs by
    // at most 4 dt^2/8 voxels = dt^2/2 x 1.3 mm over a chord of at least 15.6 mm.
    for (dt, e) in steps.iter().zip(&errs) {
        let bound = 0.5 * (*dt as f64).powi(2) * 1.3 / 15.6 + 1e-6;
        assert!(
            *e <= bound,
            "dt = {dt}: relative chord error {e} above {bound} ({errs:?})"
        );
    }
    // Where rays happen to align with the kinks the error can stall for one halving, but over
    // a 16x smaller step it must fall by far more than 16x.
    assert!(errs[4] < errs[0] / 20.0, "no convergence: {errs:?}");
}

#[test]
fn constant_box_gives_exact_chord_opencl() {
    if let Some(exec) = opencl() {
        assert!(box_errors(&exec, 0.05, "Buffer") < 2e-4);
        // PoCL's software sampler interpolates in float like the buffer path.
        assert!(box_errors(&exec, 0.05, "Image") < 2e-4);
    }
}
