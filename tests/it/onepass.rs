//! The one-pass material march (march.cl with MATERIALS): a `RayMarch` with `materials` reads
//! each sample's HU once and adds its density into its material's plane. With the voxel-wise
//! models (exact, nearest) it must give what one march per material (the `Material`
//! pre-filter's density bricks) gives, through the same `Polychromatic` node; with trilinear
//! (HU interpolated, then classified) it must give its CPU reference (nodes/kernels/march.rs)
//! on every kernel path: PoCL's eight-lane buffer march, the scalar march with Kahan sums, the
//! image path with sample groups and segments, int16 bricks, two devices and batches. With one
//! material it is the plain DRR.

use crate::common::*;

use std::sync::Arc;

use drr::engine::{Backend, Executor};
use drr::geometry::Projection;
use drr::physics::{PhysicsOptions, SpectralOptions, apply_physics, apply_physics_per_material};
use drr::vocab::{DensityCurve, DetectorResponse, DrrNode, View};
use drr::{ConeBeam, DrrGraph, Image, Renderer, Setup, Volume};

fn spectral(s: SpectralOptions) -> PhysicsOptions {
    PhysicsOptions {
        spectral: Some(s),
        ..PhysicsOptions::default()
    }
}

/// The default graph with this march (`extra`: more RayMarch fields) and bricks per device.
fn plain(model: &str, sampler: &str, bricks: usize, extra: &str) -> DrrGraph {
    let text = drr::DEFAULT_GRAPH
        .replace(
            "RayMarch(model: Trilinear, step_voxels: 0.5)",
            &format!("RayMarch(model: {model}, step_voxels: 0.5, sampler: {sampler}{extra})"),
        )
        .replace(
            "Decompose(bricks_per_device: 1)",
            &format!("Decompose(bricks_per_device: {bricks})"),
        );
    drr::parse_graph("test", &text).unwrap()
}

fn marches(g: &DrrGraph) -> usize {
    g.nodes()
        .filter(|(_, n)| matches!(n.node, DrrNode::RayMarch(_)))
        .count()
}

fn renderer<B: Backend>(
    exec: &Executor<B>,
    g: DrrGraph,
    vol: &Arc<Volume>,
    dim: [usize; 2],
    batch: usize,
) -> Renderer<B> {
    let setup = Setup {
        max_detector: dim,
        max_batch: batch,
        ..Setup::default()
    };
    Renderer::with(exec, Arc::new(g), vol.clone(), setup).unwrap()
}

fn view(angle_deg: f64) -> Projection {
    ConeBeam {
        dim: [24, 28],
        gantry_angle_deg: angle_deg,
        ..ConeBeam::default()
    }
    .projection()
}

/// Both images agree within `rel` of each pixel (at least of 1): float rounding of the same
/// sums added in another order (an empty stretch's density at once instead of sample by
/// sample, image sampling, segments) is far below 2e-5.
fn close_within(a: &Image, b: &Image, rel: f32, what: &str) {
    assert!(
        b.max() > 0.5,
        "{what}: the phantom must attenuate ({})",
        b.max()
    );
    assert_eq!(a.data.len(), b.data.len(), "{what}");
    for (i, (x, y)) in a.data.iter().zip(&b.data).enumerate() {
        assert!(
            (x - y).abs() <= rel * y.abs().max(1.0),
            "{what}: pixel {i}: {x} vs {y}"
        );
    }
}

fn close(a: &Image, b: &Image, what: &str) {
    close_within(a, b, 2e-5, what);
}

/// 3 materials x 64 bins at 120 kVp (Schneider: the phantom's air, -1000 HU, has a density,
/// so skipped empty blocks add it), and one bin at 60 keV with linear densities (air has none).
fn spectra(dir: &std::path::Path) -> Vec<(&'static str, PhysicsOptions)> {
    let mono = dir.join("mono60.csv");
    std::fs::write(&mono, "energy_keV,photons\n60,1\n").unwrap();
    let mut one_bin = SpectralOptions::deepdrr(&mono.display().to_string(), 1);
    one_bin.density = DensityCurve::Linear;
    vec![
        (
            "120 kVp x 64 bins",
            spectral(SpectralOptions::deepdrr("120kVp", 64)),
        ),
        ("60 keV, one bin", spectral(one_bin)),
    ]
}

fn one_pass_equals_per_material<B: Backend>(exec: &Executor<B>, paths: &[(&str, &str)], who: &str) {
    let dir = tempfile::tempdir().unwrap();
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let p = view(30.0);
    for (name, opts) in spectra(dir.path()) {
        for model in ["Exact", "Nearest"] {
            for &(sampler, extra) in paths {
                for bricks in [1, 3] {
                    let g = plain(model, sampler, bricks, extra);
                    let one = apply_physics(&g, &opts).unwrap();
                    let per = apply_physics_per_material(&g, &opts).unwrap();
                    assert_eq!((marches(&one), marches(&per)), (1, 3));
                    let a = renderer(exec, one, &vol, [p.rows, p.cols], 1)
                        .render(&p)
                        .unwrap();
                    let b = renderer(exec, per, &vol, [p.rows, p.cols], 1)
                        .render(&p)
                        .unwrap();
                    close(
                        &a,
                        &b,
                        &format!("{who}, {name}, {model}, {sampler}{extra}, {bricks} bricks"),
                    );
                }
            }
        }
    }
}

#[test]
fn one_march_equals_one_march_per_material_on_the_cpu_references() {
    one_pass_equals_per_material(&sim(2), &[("Buffer", "")], "sim");
}

#[test]
fn one_march_equals_one_march_per_material_on_pocl() {
    let Some(exec) = opencl_one() else { return };
    let paths = [
        ("Buffer", ""),
        ("Buffer", ", accumulator: Kahan"),
        ("Image", ""),
    ];
    one_pass_equals_per_material(&exec, &paths, "PoCL");
}

/// Trilinear (HU interpolated, then classified) and the voxel-wise models on PoCL's kernel
/// paths against the CPU reference of the same graph.
#[test]
fn the_material_march_on_pocl_is_its_cpu_reference() {
    let Some(exec) = opencl_one() else { return };
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let p = view(75.0);
    let opts = spectral(SpectralOptions::deepdrr("80kVp", 16));
    let paths = [
        ("Buffer", ""),
        ("Buffer", ", accumulator: Kahan"),
        ("Image", ""),
        ("Image", ", segments: 1, samples_per_lookup: 1"),
        ("Buffer", ", storage: I16"),
        ("Buffer", ", storage: F16"),
    ];
    for model in ["Trilinear", "Exact", "Nearest"] {
        for (sampler, extra) in paths {
            if sampler == "Image" && extra.contains("F16") {
                continue;
            }
            let g = || apply_physics(&plain(model, sampler, 2, extra), &opts).unwrap();
            let a = renderer(&exec, g(), &vol, [p.rows, p.cols], 1)
                .render(&p)
                .unwrap();
            let b = renderer(&sim(1), g(), &vol, [p.rows, p.cols], 1)
                .render(&p)
                .unwrap();
            close(
                &a,
                &b,
                &format!("PoCL vs CPU reference, {model}, {sampler}{extra}"),
            );
        }
    }
}

/// Int16 bricks hold HU less the volume's smallest, scaled to the brick's largest: the image is
/// the float one within int16's rounding (1/32767 of about 2100 HU, under 1e-4 g/cm³ a voxel).
#[test]
fn int16_material_bricks_keep_the_densities() {
    let Some(exec) = opencl_one() else { return };
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let p = view(10.0);
    let opts = spectral(SpectralOptions::deepdrr("120kVp", 64));
    for model in ["Trilinear", "Exact"] {
        let render = |extra: &str| {
            let g = apply_physics(&plain(model, "Buffer", 2, extra), &opts).unwrap();
            renderer(&exec, g, &vol, [p.rows, p.cols], 1)
                .render(&p)
                .unwrap()
        };
        close_within(
            &render(", storage: I16"),
            &render(""),
            2e-4,
            &format!("int16 vs float, {model}"),
        );
    }
}

/// Trilinear's two semantics (interpolate HU then classify, or classify then interpolate each
/// density) differ only where materials meet: the images stay within a few percent.
#[test]
fn trilinear_one_pass_is_near_the_per_material_marches() {
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let p = view(50.0);
    let opts = spectral(SpectralOptions::deepdrr("120kVp", 64));
    let g = plain("Trilinear", "Buffer", 1, "");
    let exec = sim(1);
    let a = renderer(
        &exec,
        apply_physics(&g, &opts).unwrap(),
        &vol,
        [p.rows, p.cols],
        1,
    )
    .render(&p)
    .unwrap();
    let b = renderer(
        &exec,
        apply_physics_per_material(&g, &opts).unwrap(),
        &vol,
        [p.rows, p.cols],
        1,
    )
    .render(&p)
    .unwrap();
    close_within(&a, &b, 0.05, "trilinear, one pass vs per material");
}

/// Two PoCL devices: the one pass equals one march per material (exact), the one-device image
/// (the decomposition does not show, trilinear too), and a batch of three views its views one
/// at a time.
#[test]
fn the_material_march_on_two_pocl_devices_and_in_batches() {
    if !in_child!(TWO_POCL_DEVICES) {
        return;
    }
    let Some(exec) = opencl() else { return };
    assert!(exec.devices().len() >= 2, "two PoCL devices expected");
    let one_device = opencl_one().unwrap();
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let opts = spectral(SpectralOptions::deepdrr("120kVp", 64));
    let views: Vec<Projection> = [20.0, 23.0, 26.0].map(view).to_vec();
    let dim = [views[0].rows, views[0].cols];
    for model in ["Trilinear", "Exact"] {
        let g = plain(model, "Buffer", 1, "");
        let one = || apply_physics(&g, &opts).unwrap();
        let per = apply_physics_per_material(&g, &opts).unwrap();
        let mut two = renderer(&exec, one(), &vol, dim, 3);
        assert_eq!(two.plan().parts.len(), 2, "a brick per device");
        let mut single = renderer(&one_device, one(), &vol, dim, 1);
        let mut marches = renderer(&exec, per, &vol, dim, 1);
        let batch: Vec<View> = views.iter().map(|p| View::new(*p)).collect();
        let images = two.render_batch(&batch).unwrap();
        assert_eq!(images.len(), 3);
        for (k, (img, p)) in images.iter().zip(&views).enumerate() {
            let what = format!("two devices, {model}, view {k}");
            close(
                img,
                &two.render(p).unwrap(),
                &format!("{what}: batch vs one at a time"),
            );
            close(
                img,
                &single.render(p).unwrap(),
                &format!("{what}: vs one device"),
            );
            if model == "Exact" {
                close(
                    img,
                    &marches.render(p).unwrap(),
                    &format!("{what}: vs 3 marches"),
                );
            }
        }
    }
}

/// One material of μ/ρ(E0), one bin, linear density: the one-material march gives today's
/// HuToMu render with μ_water = 0.1 (μ/ρ)(E0) 1/mm (the phantom has no HU below -1000, where
/// HuToMu clamps before interpolating), on PoCL and the CPU references.
#[test]
fn the_monochromatic_limit_of_the_material_march_is_the_plain_drr() {
    let dir = tempfile::tempdir().unwrap();
    let mono = dir.path().join("mono70.csv");
    std::fs::write(&mono, "energy_keV,photons\n70,1\n").unwrap();
    let mu_rho = drr::physics::Material::builtin("water")
        .unwrap()
        .mu_rho
        .at(70.0)
        .unwrap();
    let opts = spectral(SpectralOptions {
        spectrum: mono.display().to_string(),
        bins: 1,
        materials: vec!["water".into()],
        upper_hu: vec![],
        density: DensityCurve::Linear,
        detector: DetectorResponse::EnergyIntegrating,
        source: Default::default(),
    });
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let p = view(40.0);
    let check = |exec: &dyn Fn(DrrGraph) -> Image, who: &str| {
        for model in ["Trilinear", "Exact"] {
            let g = plain(model, "Buffer", 2, "");
            let poly = apply_physics(&g, &opts).unwrap();
            assert_eq!(marches(&poly), 1);
            let text = drr::DEFAULT_GRAPH
                .replace("model: Trilinear", &format!("model: {model}"))
                .replace(
                    "mu_water_per_mm: 0.0194",
                    &format!("mu_water_per_mm: {}", 0.1 * mu_rho),
                );
            let mono = drr::parse_graph("plain", &text).unwrap();
            close(
                &exec(poly),
                &exec(mono),
                &format!("{who}: monochromatic limit, {model}"),
            );
        }
    };
    let on = |e: &Executor<_>, g: DrrGraph| -> Image {
        renderer(e, g, &vol, [p.rows, p.cols], 1)
            .render(&p)
            .unwrap()
    };
    let s = sim(1);
    check(&|g| on(&s, g), "sim");
    if let Some(exec) = opencl_one() {
        let pocl = |g: DrrGraph| {
            renderer(&exec, g, &vol, [p.rows, p.cols], 1)
                .render(&p)
                .unwrap()
        };
        check(&pocl, "PoCL");
    }
}

/// A graph with a post-filter (one-plane tiles) marches once per material; the default graph
/// (its post-filter empty) once.
#[test]
fn post_filters_keep_one_march_per_material() {
    let text = drr::DEFAULT_GRAPH.replace(
        "PostFilter(ops: [])",
        "PostFilter(ops: [Gaussian2D(sigma_px: 1.0)])",
    );
    let opts = spectral(SpectralOptions::deepdrr("120kVp", 64));
    let g = drr::parse_graph("post", &text).unwrap();
    assert_eq!(marches(&apply_physics(&g, &opts).unwrap()), 3);
    let g = drr::parse_graph("default", drr::DEFAULT_GRAPH).unwrap();
    assert_eq!(marches(&apply_physics(&g, &opts).unwrap()), 1);
}

/// Bad material bounds in a graph file are refused by field name.
#[test]
fn bad_march_materials_are_refused_by_name() {
    let text = drr::DEFAULT_GRAPH.replace(
        "RayMarch(model: Trilinear, step_voxels: 0.5)",
        "RayMarch(model: Trilinear, step_voxels: 0.5, materials: (upper_hu: [350, -800]))",
    );
    let e = drr::parse_graph("bad", &text).unwrap_err().to_string();
    assert!(
        e.contains("materials.upper_hu") && e.contains("ascending"),
        "{e}"
    );
}

/// A frame smaller than the session's detector: the M-plane image is laid out for the frame's
/// size (planes of rows x cols), as `Polychromatic` reads it.
#[test]
fn a_frame_smaller_than_the_session_keeps_its_planes_apart() {
    let vol = Arc::new(drr::phantom::thorax([30, 28, 24]));
    let p = view(60.0);
    let opts = spectral(SpectralOptions::deepdrr("120kVp", 64));
    let g = plain("Exact", "Buffer", 2, "");
    let exec = sim(1);
    let big = [p.rows + 6, p.cols + 8];
    let a = renderer(&exec, apply_physics(&g, &opts).unwrap(), &vol, big, 2)
        .render(&p)
        .unwrap();
    let b = renderer(
        &exec,
        apply_physics_per_material(&g, &opts).unwrap(),
        &vol,
        [p.rows, p.cols],
        1,
    )
    .render(&p)
    .unwrap();
    close(&a, &b, "one pass in a larger session vs per material");
}
