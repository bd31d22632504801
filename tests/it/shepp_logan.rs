//! The 3D Shepp-Logan phantom: renders of its voxelisation against the analytic line integrals
//! of the continuous ellipsoids. The gap is the voxelisation (partial volumes at the edges),
//! so it must shrink as the grid refines; the ray models add little on top.

use crate::common::*;

use std::sync::Arc;

use drr::geometry::ConeBeam;
use drr::phantom::{analytic_projection, shepp_logan_3d, voxelize};

fn psnr(img: &drr::Image, truth: &[f64]) -> f64 {
    let max = truth.iter().copied().fold(0.0, f64::max);
    let mse = img
        .data
        .iter()
        .zip(truth)
        .map(|(&v, &t)| (v as f64 - t).powi(2))
        .sum::<f64>()
        / truth.len() as f64;
    20.0 * (max / mse.sqrt()).log10()
}

#[test]
fn renders_approach_the_analytic_line_integrals() {
    let e = shepp_logan_3d(50.0);
    let exec = sim(1);
    let views: Vec<_> = [0.0, 60.0, 135.0]
        .iter()
        .map(|&a| {
            ConeBeam {
                sad_mm: 400.0,
                sid_mm: 600.0,
                dim: [48, 48],
                detector_size_mm: [170.0, 170.0],
                gantry_angle_deg: a,
                vup: [0.3, 0.0, 1.0],
                ..ConeBeam::default()
            }
            .projection()
        })
        .collect();
    let mut results = Vec::new();
    for (dims, spacing, ss) in [([40usize, 40, 40], 2.6, 3usize), ([80, 80, 80], 1.3, 2)] {
        let vol = Arc::new(voxelize(&e, dims, [spacing; 3], ss));
        for model in ["Exact", "Trilinear"] {
            let g = march_graph(model, 0.25, 2, "Buffer");
            let worst = views
                .iter()
                .map(|p| psnr(&render(&exec, &g, &vol, p), &analytic_projection(&e, p)))
                .fold(f64::INFINITY, f64::min);
            eprintln!(
                "Shepp-Logan {dims:?} at {spacing} mm, {model}: PSNR {worst:.1} dB (worst of {} views)",
                views.len()
            );
            results.push((dims[0], model, worst));
        }
    }
    for &(n, model, db) in &results {
        // Measured (worst view): 25.1 dB exact and 25.7 dB trilinear at 40^3; 30.9 and 32.1 dB
        // at 80^3. Each halving of the voxel gains about 6 dB: the error is the voxelisation.
        let floor = if n == 40 { 24.0 } else { 29.5 };
        assert!(
            db >= floor,
            "{model} at {n}^3: PSNR {db:.1} dB below {floor}"
        );
    }
    for model in ["Exact", "Trilinear"] {
        let at = |n| results.iter().find(|r| r.0 == n && r.1 == model).unwrap().2;
        assert!(
            at(80) > at(40) + 4.5,
            "{model}: halving the voxel size must gain over 4.5 dB ({:.1} -> {:.1})",
            at(40),
            at(80)
        );
    }
}

#[test]
fn analytic_chords_are_right() {
    // A sphere of radius 10 mm and density 0.5: the central ray sees 20 mm, an offset one
    // 2 sqrt(100 - 36).
    let s = drr::phantom::Ellipsoid {
        centre_mm: [0.0; 3],
        semi_axes_mm: [10.0; 3],
        axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        density: 0.5,
    };
    let p = parallel(
        [1.0, 0.0, 0.0],
        [50.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        1,
        3,
        6.0,
    );
    let v = analytic_projection(&[s], &p);
    assert!((v[1] - 10.0).abs() < 1e-12);
    assert!((v[0] - 0.5 * 2.0 * 64f64.sqrt()).abs() < 1e-12 && (v[2] - v[0]).abs() < 1e-12);
}
