//! Every OpenCL kernel against its CPU reference (nodes/kernels/), through graphs that put
//! each operation on the OpenCL device and the same graphs on the simulated backend, which runs
//! the references.
//!
//! Tolerances: buffer kernels use the same f32 operations in the same order, with contraction
//! off and correctly rounded division, so line integrals agree to a few ulp (1e-6 relative).
//! PoCL's image sampler interpolates in float too (1e-5). exp() may differ by the 3 ulp
//! OpenCL allows, and a 16-bit window rounds, so windowed images may differ by one unit.

use crate::common::*;

use drr::ConeBeam;

fn ops_graph(sampler: &str, model: &str, global: &str) -> String {
    ops_graph_with(&format!("model: {model}, sampler: {sampler}"), global)
}

/// The graph of every operation, its march set by `march` (RayMarch fields).
fn ops_graph_with(march: &str, global: &str) -> String {
    format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(bricks_per_device: 3),
            "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.02), GainOffset(gain: 1.5, offset: 0.0)]),
            "march": RayMarch(step_voxels: 0.7, {march}),
            "post": PostFilter(ops: [GainOffset(gain: 0.5, offset: 0.001)]),
            "sum": Composite(on: Kind(Cpu)),
            "film": GlobalFilter(ops: [{global}], on: Kind(Cpu)),
        }}, edges: [("split", "mu"), ("mu", "march"), ("march", "post"), ("post", "sum"), ("sum", "film")])"#
    )
}

fn rel_diff(a: &drr::Image, b: &drr::Image) -> f32 {
    max_abs_diff(a, b) / a.max().abs().max(1e-30)
}

#[test]
fn kernels_match_their_cpu_references() {
    let Some(cl) = opencl_one() else { return };
    let cpu = sim(1);
    let vol = std::sync::Arc::new(drr::phantom::thorax([36, 32, 28]));
    let p = ConeBeam {
        dim: [40, 44],
        gantry_angle_deg: 30.0,
        ..ConeBeam::default()
    }
    .projection();
    for sampler in ["Buffer", "Image"] {
        for model in ["Trilinear", "Nearest", "Exact"] {
            // Line integral path: every kernel but exp and the window.
            let g = ops_graph(
                sampler,
                model,
                "GainOffset(gain: 2.0, offset: -0.1), Invert",
            );
            let (a, b) = (render(&cl, &g, &vol, &p), render(&cpu, &g, &vol, &p));
            let tol = if sampler == "Buffer" { 1e-6 } else { 1e-5 };
            assert!(
                rel_diff(&a, &b) <= tol,
                "{sampler} {model}: relative difference {}",
                rel_diff(&a, &b)
            );
            // Beer-Lambert and the automatic 16-bit window.
            let g = ops_graph(sampler, model, "BeerLambert, Window16Auto");
            let (a, b) = (render(&cl, &g, &vol, &p), render(&cpu, &g, &vol, &p));
            assert!(a.max() > 60000.0, "window must span the range");
            assert!(
                max_abs_diff(&a, &b) <= 1.0,
                "{sampler} {model}: windowed images differ by {}",
                max_abs_diff(&a, &b)
            );
            let g = ops_graph(sampler, model, "Window16(low: 0.0, high: 0.5)");
            let (a, b) = (render(&cl, &g, &vol, &p), render(&cpu, &g, &vol, &p));
            assert!(max_abs_diff(&a, &b) <= 1.0);
        }
    }
}

/// The image path's kernel settings (march.cl's GROUP and SEGMENTS) and the Kahan accumulator
/// change how a ray's samples are grouped and summed, not what they add up to: each variant
/// agrees with the CPU reference (which takes each ray whole) as the defaults do, within the
/// image sampler's 1e-5. The plan names the settings.
#[test]
fn march_kernel_settings_match_the_cpu_reference() {
    let Some(cl) = opencl_one() else { return };
    let cpu = sim(1);
    let vol = std::sync::Arc::new(drr::phantom::thorax([36, 32, 28]));
    let p = ConeBeam {
        dim: [40, 44],
        gantry_angle_deg: 30.0,
        ..ConeBeam::default()
    }
    .projection();
    let film = "GainOffset(gain: 2.0, offset: -0.1)";
    for model in ["Trilinear", "Nearest"] {
        for (lookup, segments, acc) in [
            (1, 1, "Auto"),
            (4, 2, "Kahan"),
            (64, 16, "Auto"),
            (16, 4, "Double"),
        ] {
            let settings =
                format!("samples_per_lookup: {lookup}, segments: {segments}, accumulator: {acc}");
            let march = format!("model: {model}, sampler: Image, {settings}");
            let g = ops_graph_with(&march, film);
            let (a, b) = (render(&cl, &g, &vol, &p), render(&cpu, &g, &vol, &p));
            assert!(
                rel_diff(&a, &b) <= 1e-5,
                "{model} {settings}: relative difference {}",
                rel_diff(&a, &b)
            );
        }
    }
    let g = ops_graph_with("sampler: Image, samples_per_lookup: 4, segments: 2", film);
    let graph = std::sync::Arc::new(drr::parse_graph("settings", &g).unwrap());
    let r = drr::Renderer::new(&cl, graph, vol.clone(), [p.rows, p.cols]).unwrap();
    let plan = r.plan().to_string();
    assert!(
        plan.contains("march[0]") && plan.contains("(samples_per_lookup: 4, segments: 2)"),
        "{plan}"
    );
}
