//! Voxel storage: int16 (scaled to each brick's largest |value|) and half renders stay within
//! their quantisation error of float32, on the CPU reference and on OpenCL (buffers, and PoCL's
//! image sampler for int16), for every ray model.
//!
//! Bounds: int16 rounds each voxel by at most max|v| / 65534, so a line integral of length L
//! errs by at most L max|v| / 65534; half rounds each value by 2^-11 of itself, so by at most
//! 2^-11 of the line integral (plus the model's own interpolation of those errors).

use crate::common::*;

use std::sync::Arc;

use drr::ConeBeam;

fn graph(model: &str, storage: &str, sampler: &str) -> String {
    march_graph(model, 0.5, 2, sampler)
        .replace("RayMarch(", &format!("RayMarch(storage: {storage}, "))
}

fn vol() -> Arc<drr::Volume> {
    volume(
        [30, 26, 22],
        [1.2, 1.0, 1.5],
        [-18.0, -13.0, -16.0],
        |x, y, z| {
            if (x + y + z) % 9 == 0 {
                0.0
            } else {
                0.008 + 0.0017 * ((x * 7 + y * 3 + z * 5) % 17) as f32
            }
        },
    )
}

fn check<B: drr::engine::Backend>(exec: &drr::engine::Executor<B>, samplers: &[&str]) {
    let v = vol();
    let max_v = v.data.iter().copied().fold(0f32, f32::max) as f64;
    let p = ConeBeam {
        sad_mm: 250.0,
        sid_mm: 450.0,
        dim: [30, 34],
        detector_size_mm: [90.0, 100.0],
        gantry_angle_deg: 40.0,
        ..ConeBeam::default()
    }
    .projection();
    let longest_mm = v.diagonal_mm();
    for model in ["Exact", "Trilinear", "Nearest"] {
        let f32_img = render(exec, &graph(model, "F32", "Buffer"), &v, &p);
        assert!(f32_img.max() > 0.1);
        for &sampler in samplers {
            let i16 = render(exec, &graph(model, "I16", sampler), &v, &p);
            let bound = longest_mm * max_v / 65534.0 * 1.01 + 1e-6;
            let d = max_abs_diff(&i16, &f32_img) as f64;
            assert!(d <= bound, "{model} {sampler} I16: {d} above {bound}");
            assert!(d > 0.0, "{model} {sampler} I16 must actually quantise");
        }
        let f16 = render(exec, &graph(model, "F16", "Buffer"), &v, &p);
        for (a, b) in f16.data.iter().zip(&f32_img.data) {
            let bound = (*b as f64).abs() * 2f64.powi(-11) * 1.01 + 1e-6;
            assert!(((a - b) as f64).abs() <= bound, "{model} F16: {a} vs {b}");
        }
    }
}

#[test]
fn sixteen_bit_storage_stays_within_its_quantisation_error_cpu_reference() {
    check(&sim(1), &["Buffer", "Image"]);
}

#[test]
fn sixteen_bit_storage_stays_within_its_quantisation_error_opencl() {
    if let Some(exec) = opencl_one() {
        check(&exec, &["Buffer", "Image"]);
    }
}

#[test]
fn opencl_storage_matches_the_cpu_mirror() {
    let Some(cl) = opencl_one() else { return };
    let cpu = sim(1);
    let v = vol();
    let p = ConeBeam {
        sad_mm: 250.0,
        sid_mm: 450.0,
        dim: [24, 28],
        detector_size_mm: [90.0, 100.0],
        gantry_angle_deg: 110.0,
        ..ConeBeam::default()
    }
    .projection();
    for model in ["Exact", "Trilinear"] {
        for (storage, sampler, tol) in [
            ("I16", "Buffer", 1e-6),
            ("F16", "Buffer", 1e-6),
            ("I16", "Image", 1e-5),
        ] {
            let g = graph(model, storage, sampler);
            let (a, b) = (render(&cl, &g, &v, &p), render(&cpu, &g, &v, &p));
            let rel = max_abs_diff(&a, &b) / b.max();
            assert!(
                rel <= tol,
                "{model} {storage} {sampler}: relative difference {rel}"
            );
        }
    }
}
