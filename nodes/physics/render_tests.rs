//! The physics graph rendered: analytic slabs, the monochromatic limit, noise statistics, the
//! scatter of a uniform field, and every physics kernel on OpenCL against its CPU reference.

use std::sync::Arc;

use super::graph::{
    NoiseOptions, PhysicsOptions, ScatterOptions, SpectralOptions, apply_physics,
    apply_physics_per_material,
};
use super::scatter::ScatterWidth;
use super::{Bins, Detector, DetectorKind, Material, Spectrum};
use crate::geometry::{Projection, Source};
use crate::render::{DrrGraph, Image, Renderer, open_opencl, open_simulated, parse_graph};
use crate::vocab::{DensityCurve, DrrNode, ScatterFrom};
use crate::volume::{Units, Volume};
use drr_engine::backend::sim::SimDevice;

/// A 20 mm cube (1 mm voxels) of `hu`, centred on the origin.
fn cube(hu: f32) -> Arc<Volume> {
    Arc::new(
        Volume::new(
            [20, 20, 20],
            [1.0; 3],
            [-9.5; 3],
            Volume::identity_direction(),
            Units::Hounsfield,
            vec![hu; 8000],
        )
        .unwrap(),
    )
}

/// Parallel rays along +x through the cube: `n` x `n` pixels within its middle 16 mm.
fn through(n: usize) -> Projection {
    let step = 16.0 / n as f64;
    let h = 0.5 * step * (n as f64 - 1.0);
    Projection {
        rows: n,
        cols: n,
        source: Source::Direction([1.0, 0.0, 0.0]),
        pixel00_in_world: [40.0, -h, h],
        col_step_in_world: [0.0, step, 0.0],
        row_step_in_world: [0.0, 0.0, -step],
    }
}

fn exact_graph() -> DrrGraph {
    let text = crate::DEFAULT_GRAPH.replace("model: Trilinear", "model: Exact");
    parse_graph("default", &text).unwrap()
}

fn sim(n: usize) -> drr_engine::Executor<drr_engine::backend::sim::SimBackend> {
    open_simulated(
        (0..n)
            .map(|i| SimDevice::cpu(&format!("sim{i}")).context(0))
            .collect(),
    )
}

fn render_on<B: drr_engine::Backend>(
    exec: &drr_engine::Executor<B>,
    g: DrrGraph,
    v: &Arc<Volume>,
    p: &Projection,
) -> Image {
    let mut r = Renderer::new(exec, Arc::new(g), v.clone(), [p.rows, p.cols]).unwrap();
    r.render(p).unwrap()
}

fn render(g: DrrGraph, v: &Arc<Volume>, p: &Projection) -> Image {
    render_on(&sim(1), g, v, p)
}

/// One material, one energy: a spectrum file of one line.
fn mono(dir: &std::path::Path, e_kev: f64, material: &str) -> SpectralOptions {
    let path = dir.join(format!("mono{e_kev}.csv"));
    std::fs::write(&path, format!("energy_keV,photons\n{e_kev},1\n")).unwrap();
    SpectralOptions {
        spectrum: path.display().to_string(),
        bins: 1,
        materials: vec![material.to_string()],
        upper_hu: vec![],
        density: DensityCurve::Linear,
        detector: crate::vocab::DetectorResponse::EnergyIntegrating,
        source: super::graph::MaterialSource::Thresholds,
    }
}

fn spectral(s: SpectralOptions) -> PhysicsOptions {
    PhysicsOptions {
        spectral: Some(s),
        ..PhysicsOptions::default()
    }
}

/// Beer-Lambert through 20 mm of water at 60 keV: -ln(I/I0) = (μ/ρ) ρ x with NIST's μ/ρ of
/// water at 60 keV, 0.2059 cm²/g (XCOM, with coherent scattering), ρ = 1 g/cm³ at 0 HU.
#[test]
fn water_slab_at_60_kev_is_beer_lambert() {
    let dir = tempfile::tempdir().unwrap();
    let g = apply_physics(&exact_graph(), &spectral(mono(dir.path(), 60.0, "water"))).unwrap();
    let img = render(g, &cube(0.0), &through(4));
    let expected = 0.2059 * 1.0 * 2.0; // cm²/g * g/cm³ * cm
    for &v in &img.data {
        assert!(
            (v as f64 - expected).abs() < 2e-3 * expected,
            "{v} vs {expected}"
        );
    }
}

/// The monochromatic limit: one bin, one material of μ/ρ(E0) and linear density gives today's
/// HuToMu render with μ_water = 0.1 (μ/ρ)(E0) 1/mm, on a CT-like phantom.
#[test]
fn one_bin_one_material_is_todays_render() {
    let dir = tempfile::tempdir().unwrap();
    let e0 = 70.0;
    let mu_rho = Material::builtin("water").unwrap().mu_rho.at(e0).unwrap();
    let vol = Arc::new(crate::phantom::thorax([24, 22, 20]));
    let p = crate::ConeBeam {
        dim: [20, 24],
        ..crate::ConeBeam::default()
    }
    .projection();
    let g = apply_physics(&exact_graph(), &spectral(mono(dir.path(), e0, "water"))).unwrap();
    let poly = render(g, &vol, &p);
    let mu = (0.1 * mu_rho) as f32;
    let text = crate::DEFAULT_GRAPH
        .replace("model: Trilinear", "model: Exact")
        .replace("mu_water_per_mm: 0.0194", &format!("mu_water_per_mm: {mu}"));
    let plain = render(parse_graph("plain", &text).unwrap(), &vol, &p);
    assert!(
        plain.max() > 1.0,
        "the phantom must attenuate: {}",
        plain.max()
    );
    for (a, b) in poly.data.iter().zip(&plain.data) {
        assert!((a - b).abs() <= 1e-5 * b.max(1.0), "{a} vs {b}");
    }
}

/// Beam hardening through the cube at 120 kVp, 3 materials (0 HU is soft tissue at Schneider's
/// 1.03 g/cm³): the 64-bin f32 render against the float64 sum over every spectrum line.
#[test]
fn soft_tissue_slab_at_120_kvp_matches_the_f64_sum() {
    let g = apply_physics(
        &exact_graph(),
        &spectral(SpectralOptions::deepdrr("120kVp", 64)),
    )
    .unwrap();
    let marches = g
        .nodes()
        .filter(|(_, n)| matches!(n.node, DrrNode::RayMarch(_)))
        .count();
    assert_eq!(marches, 1, "one march for the three materials");
    let img = render(g, &cube(0.0), &through(2));
    let tissue = Material::builtin("soft_tissue").unwrap();
    let exact = Bins::exact(
        &Spectrum::builtin("120kVp").unwrap(),
        &Detector::ideal(DetectorKind::EnergyIntegrating),
        &[
            &Material::builtin("air").unwrap().mu_rho,
            &tissue.mu_rho,
            &Material::builtin("bone_cortical").unwrap().mu_rho,
        ],
    )
    .unwrap();
    let expected = exact.line_integral(&[0.0, 1.03 * 20.0, 0.0, 0.0]);
    for &v in &img.data {
        assert!(
            (v as f64 - expected).abs() < 5e-4 * expected,
            "{v} vs {expected}"
        );
    }
    // Beam hardening: less than the spectrum's mean attenuation would give.
    let mean_e = Spectrum::builtin("120kVp").unwrap().mean_energy_kev();
    let naive = 0.1 * tissue.mu_rho.at(mean_e).unwrap() * 1.03 * 20.0;
    assert!(expected < naive * 1.2, "{expected} vs {naive}");
}

fn noise_only(photons: f64, seed: u64) -> PhysicsOptions {
    PhysicsOptions {
        noise: Some(NoiseOptions {
            photons_per_pixel: photons,
            electronic_sigma: 0.0,
            seed,
        }),
        ..PhysicsOptions::default()
    }
}

/// Intensity output (the tail's BeerLambert), noise on I/I0 = exp(-μ x).
fn exponential(mut g: DrrGraph) -> DrrGraph {
    if let DrrNode::GlobalFilter(f) = g.node_mut(g.output) {
        f.ops.insert(0, crate::vocab::GlobalOp::BeerLambert);
    }
    g
}

/// Counts behind the water cube: per-pixel mean and variance of k against Poisson(N0 I/I0)
/// over 4096 pixels; the same seed gives the same image on one or two devices, another seed
/// another image.
#[test]
fn noise_counts_are_poisson_and_seeded() {
    let n0 = 2000.0;
    let (vol, p) = (cube(0.0), through(64));
    let plain = render(exponential(exact_graph()), &vol, &p);
    let i = plain.data[0] as f64;
    let g = apply_physics(&exponential(exact_graph()), &noise_only(n0, 7)).unwrap();
    let img = render(g, &vol, &p);
    let k: Vec<f64> = img.data.iter().map(|&v| v as f64 * n0).collect();
    let lambda = n0 * i;
    let mean = k.iter().sum::<f64>() / k.len() as f64;
    let var = k.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k.len() - 1) as f64;
    let se = (lambda / k.len() as f64).sqrt();
    assert!(
        (mean - lambda).abs() < 4.0 * se,
        "mean {mean} vs λ {lambda}"
    );
    // The variance's standard error is about λ sqrt(2 / n).
    assert!(
        (var - lambda).abs() < 4.0 * lambda * (2.0 / k.len() as f64).sqrt(),
        "variance {var} vs λ {lambda}"
    );
    assert!(
        k.iter().all(|x| (x - x.round()).abs() < 1e-3 * x.max(1.0)),
        "whole counts"
    );
    let two = render_on(
        &sim(2),
        apply_physics(&exponential(exact_graph()), &noise_only(n0, 7)).unwrap(),
        &vol,
        &p,
    );
    assert_eq!(two.data, img.data, "the device split changes no draw");
    let other = render(
        apply_physics(&exponential(exact_graph()), &noise_only(n0, 8)).unwrap(),
        &vol,
        &p,
    );
    assert_ne!(other.data, img.data);
}

/// A uniform field (every pixel behind the same 20 mm): the normalised kernel gives
/// S = spr P everywhere, up to the detector's edges.
#[test]
fn scatter_of_a_uniform_field_is_spr_times_the_primary() {
    let (vol, p) = (cube(200.0), through(24));
    let plain = render(exponential(exact_graph()), &vol, &p);
    let opts = PhysicsOptions {
        scatter: Some(ScatterOptions {
            spr: 0.4,
            width: ScatterWidth::Pixels(5.0),
            source: ScatterFrom::Primary,
        }),
        ..PhysicsOptions::default()
    };
    let img = render(
        apply_physics(&exponential(exact_graph()), &opts).unwrap(),
        &vol,
        &p,
    );
    for (a, b) in img.data.iter().zip(&plain.data) {
        assert!((a - 1.4 * b).abs() < 1e-5, "{a} vs 1.4 x {b}");
    }
}

/// Every physics kernel on OpenCL against its CPU reference: 3 materials at 80 kVp, scatter
/// and noise on the thorax phantom, line integrals out.
#[test]
fn physics_kernels_match_their_cpu_references() {
    let cl = match open_opencl(&|d| d.id.0 == 0) {
        Ok(cl) => cl,
        Err(e) if std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1") => {
            eprintln!("skipped (DRR_SKIP_OPENCL=1): {e}");
            return;
        }
        Err(e) => panic!("no OpenCL device ({e}); set DRR_SKIP_OPENCL=1 to skip"),
    };
    let vol = Arc::new(crate::phantom::thorax([30, 28, 24]));
    let p = crate::ConeBeam {
        dim: [32, 36],
        gantry_angle_deg: 30.0,
        ..crate::ConeBeam::default()
    }
    .projection();
    let opts = PhysicsOptions {
        spectral: Some(SpectralOptions::deepdrr("80kVp", 32)),
        scatter: Some(ScatterOptions {
            spr: 0.3,
            width: ScatterWidth::Pixels(4.0),
            source: ScatterFrom::SingleScatter,
        }),
        noise: Some(NoiseOptions {
            photons_per_pixel: 1e4,
            electronic_sigma: 3.0,
            seed: 11,
        }),
    };
    let graph = || {
        apply_physics(
            &parse_graph("default", crate::DEFAULT_GRAPH).unwrap(),
            &opts,
        )
        .unwrap()
    };
    let (a, b) = (render_on(&cl, graph(), &vol, &p), render(graph(), &vol, &p));
    assert!(b.max() > 0.5, "the phantom must attenuate: {}", b.max());
    // The march, exp and log may differ in their last bits between devices, which moves λ by
    // about 1e-6 λ: a count on the edge of a step of its sampler then flips by one. So: the
    // same reading, or one photon apart (1/N0 in I/I0), in few pixels.
    let n0 = 1e4f32;
    let mut flipped = 0;
    for (x, y) in a.data.iter().zip(&b.data) {
        let (ix, iy) = ((-x).exp(), (-y).exp());
        if (ix - iy).abs() > 1e-5 * iy.abs().max(1.0 / n0) {
            flipped += 1;
            assert!((ix - iy).abs() <= 1.01 / n0, "I/I0 {ix} vs {iy}");
        }
    }
    assert!(
        flipped * 20 <= a.data.len(),
        "{flipped} of {} pixels differ",
        a.data.len()
    );
    eprintln!(
        "{flipped} of {} noisy pixels one photon apart",
        a.data.len()
    );
    // Without noise, the whole image agrees closely.
    let quiet = PhysicsOptions {
        noise: None,
        ..opts.clone()
    };
    let g = || {
        apply_physics(
            &parse_graph("default", crate::DEFAULT_GRAPH).unwrap(),
            &quiet,
        )
        .unwrap()
    };
    let (a, b) = (render_on(&cl, g(), &vol, &p), render(g(), &vol, &p));
    for (x, y) in a.data.iter().zip(&b.data) {
        assert!((x - y).abs() <= 2e-5 * y.abs().max(1.0), "{x} vs {y}");
    }
}

/// No physics asked for: the graph is not touched (no Material, Polychromatic or detector
/// node); noise alone adds one GlobalFilter and keeps one march.
#[test]
fn physics_nodes_appear_only_when_asked_for() {
    assert!(PhysicsOptions::default().is_empty());
    let g = apply_physics(&exact_graph(), &noise_only(100.0, 1)).unwrap();
    let kinds: Vec<&str> = g
        .nodes()
        .map(|(_, n)| drr_engine::Node::kind(&n.node))
        .collect();
    assert_eq!(
        kinds.iter().filter(|k| **k == "RayMarch").count(),
        1,
        "{kinds:?}"
    );
    assert!(!kinds.contains(&"Polychromatic"), "{kinds:?}");
    assert!(g.nodes().any(|(_, n)| n.name == "detector"));
}

/// A polychromatic graph is refused across MPI ranks (partial sums would be exponentiated
/// apart); the plain and the noise-only graphs are sums and pass.
#[test]
fn polychromatic_graphs_are_refused_across_ranks() {
    let dir = tempfile::tempdir().unwrap();
    let poly = apply_physics(&exact_graph(), &spectral(mono(dir.path(), 60.0, "water"))).unwrap();
    let e = crate::cluster::check_linear(&poly).unwrap_err();
    assert!(e.to_string().contains("MPI ranks"), "{e}");
    assert!(e.is_bad_input(), "{e}");
    crate::cluster::check_linear(&exact_graph()).unwrap();
    let noisy = apply_physics(&exact_graph(), &noise_only(1e4, 1)).unwrap();
    crate::cluster::check_linear(&noisy).unwrap();
}

/// The thorax coded by labels drawn from its own thresholds renders the thresholds' image, on
/// the CPU mirror and on OpenCL alike (`coded_density` decodes the threshold densities bit for
/// bit), with the trilinear march and two bricks.
#[test]
fn label_graphs_render_the_threshold_image_on_every_backend() {
    use super::labels::{LabelMaterials, code_labels};
    let vol = crate::phantom::thorax([30, 28, 24]);
    let bounds = super::materials::DEEPDRR_THRESHOLDS_HU;
    let labels = Volume {
        data: vol
            .data
            .iter()
            .map(|&h| bounds.iter().filter(|&&t| t < h).count() as f32)
            .collect::<Vec<f32>>()
            .into(),
        ..vol.clone()
    };
    let map = LabelMaterials::parse("0=air,1=soft_tissue,2=bone_cortical").unwrap();
    let points = DensityCurve::Schneider.model().kernel_points();
    let coded = Arc::new(code_labels(&vol, &labels, &map, &points).unwrap());
    let p = crate::ConeBeam {
        dim: [24, 28],
        gantry_angle_deg: 70.0,
        ..crate::ConeBeam::default()
    }
    .projection();
    let options = |source| {
        let mut s = SpectralOptions::deepdrr("100kVp", 16);
        s.source = source;
        spectral(s)
    };
    let text = crate::DEFAULT_GRAPH.replace("bricks_per_device: 1", "bricks_per_device: 2");
    let plain = parse_graph("default", &text).unwrap();
    let graph = |source| apply_physics(&plain, &options(source)).unwrap();
    // The coded volume is not HU: labels march per material, whatever thresholds do.
    let marches = graph(super::MaterialSource::Labels)
        .nodes()
        .filter(|(_, n)| matches!(n.node, DrrNode::RayMarch(_)))
        .count();
    assert_eq!(marches, 3, "one march per material");
    // The thresholds per material too: their one-pass march interpolates HU before classifying,
    // which differs where materials meet.
    let thresholds =
        apply_physics_per_material(&plain, &options(super::MaterialSource::Thresholds)).unwrap();
    let by_hu = render(thresholds, &Arc::new(vol), &p);
    let by_label = render(graph(super::MaterialSource::Labels), &coded, &p);
    assert!(
        by_hu.max() > 0.5,
        "the phantom must attenuate: {}",
        by_hu.max()
    );
    // Both march per material: bit for bit.
    for (x, y) in by_label.data.iter().zip(&by_hu.data) {
        assert_eq!(x.to_bits(), y.to_bits(), "{x} vs {y}");
    }
    match open_opencl(&|d| d.id.0 == 0) {
        Ok(cl) => {
            let on_cl = render_on(&cl, graph(super::MaterialSource::Labels), &coded, &p);
            for (x, y) in on_cl.data.iter().zip(&by_label.data) {
                assert!((x - y).abs() <= 2e-5 * y.abs().max(1.0), "{x} vs {y}");
            }
        }
        Err(e) if std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1") => {
            eprintln!("OpenCL skipped (DRR_SKIP_OPENCL=1): {e}")
        }
        Err(e) => panic!("no OpenCL device ({e}); set DRR_SKIP_OPENCL=1 to skip"),
    }
}
