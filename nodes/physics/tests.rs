//! Tests across the physics files: beam hardening through slabs against float64 sums over the
//! same tables, and the monochromatic limit against today's renderer.

use std::sync::Arc;

use super::*;
use crate::geometry::{ConeBeam, Projection, Source};
use crate::volume::{Units, Volume};

/// Parallel rays along +x, one pixel.
fn along_x() -> Projection {
    Projection {
        rows: 1,
        cols: 1,
        source: Source::Direction([1.0, 0.0, 0.0]),
        pixel00_in_world: [1000.0, 0.0, 0.0],
        col_step_in_world: [0.0, 1.0, 0.0],
        row_step_in_world: [0.0, 0.0, 1.0],
    }
}

/// A slab `thickness_mm` thick along x of one labelled material at its nominal density, as
/// the library builds it: label volume -> materials -> exact line integral.
fn slab_line_integral(material: &Material, thickness_mm: f64) -> f64 {
    let labels = Volume::new(
        [1, 1, 1],
        [thickness_mm, 1.0, 1.0],
        [0.0; 3],
        Volume::identity_direction(),
        Units::MuPerMm,
        vec![1.0],
    )
    .unwrap();
    let table = [LabelEntry {
        label: 1,
        material: 0,
        density_g_cm3: Some(material.nominal_density_g_cm3),
    }];
    let mv = materials::from_labels(&labels, None, &table, 1, &DensityModel::linear()).unwrap();
    line_integrals(&mv, &along_x(), LineModel::Exact)[0][0]
}

/// -ln(I/I0) behind `rho_x` g/cm³·mm of one material, summed over every line of the spectrum
/// in float64, written out apart from `Bins`.
fn reference_line_integral(s: &Spectrum, mu: &MuTable, rho_x: f64, integrating: bool) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (e, n) in s.lines() {
        let w = if integrating { n * e } else { n };
        num += w * (-0.1 * mu.at(e).unwrap() * rho_x).exp();
        den += w;
    }
    -(num / den).ln()
}

/// Beam hardening: through water (to 300 mm) and aluminium (to 40 mm), for every spectrum and
/// both detectors, the f32 kernel loop over 64 bins against the float64 sum over every 0.5 keV
/// line. The effective attenuation coefficient -ln(I/I0)/x falls with thickness, stays above
/// μ at the top energy, and starts near the spectrum-weighted mean of μ. The error is the
/// binning's: each bin's coefficient is its lines' weighted mean, exact to first order in the
/// thickness, so what remains is second order, the spread of μ within a bin times the line
/// integral squared (the worst case, printed, is about 3.4e-4; the bound is 5e-4), and it falls
/// as bins are added.
#[test]
fn beam_hardening_through_water_and_aluminium() {
    let mut worst: f64 = 0.0;
    for (name, thicknesses) in [
        ("water", [5.0, 20.0, 50.0, 100.0, 200.0, 300.0]),
        ("aluminium", [0.5, 2.0, 5.0, 10.0, 20.0, 40.0]),
    ] {
        let m = Material::builtin(name).unwrap();
        for sname in spectrum::builtin_names() {
            let s = Spectrum::builtin(sname).unwrap();
            for kind in [
                DetectorKind::EnergyIntegrating,
                DetectorKind::PhotonCounting,
            ] {
                let integrating = kind == DetectorKind::EnergyIntegrating;
                let bins = Bins::new(&s, &Detector::ideal(kind), &[&m.mu_rho], 64).unwrap();
                let exact = Bins::exact(&s, &Detector::ideal(kind), &[&m.mu_rho]).unwrap();
                let table = bins.to_f32();
                let mut last_mu = f64::INFINITY;
                for x in thicknesses {
                    let l = slab_line_integral(&m, x);
                    // The brick stores densities in f32.
                    let rho32 = m.nominal_density_g_cm3 as f32 as f64;
                    assert!((l - rho32 * x).abs() < 1e-9 * l, "{name} {x} mm: {l}");
                    let want = reference_line_integral(&s, &m.mu_rho, l, integrating);
                    // Bins::exact is the same sum, arranged as bins.
                    let e = exact.line_integral(&[l, 0.0, 0.0, 0.0]);
                    assert!((e - want).abs() < 1e-12 * want.max(1.0), "{e} vs {want}");
                    let got = table.line_integral([l as f32, 0.0, 0.0, 0.0]) as f64;
                    let rel = (got - want).abs() / want;
                    assert!(
                        rel < 5e-4,
                        "{name} {x} mm {sname} {kind:?}: {got} vs {want}"
                    );
                    worst = worst.max(rel);
                    let mu_eff = want / x;
                    assert!(mu_eff < last_mu, "{name} {sname} {x} mm: μ_eff {mu_eff}");
                    last_mu = mu_eff;
                }
                let rho = m.nominal_density_g_cm3;
                let (_, e_max) = s.range_kev();
                let mu_top = 0.1 * m.mu_rho.at(e_max).unwrap() * rho;
                assert!(
                    last_mu > mu_top,
                    "{name} {sname}: {last_mu} vs μ({e_max}) {mu_top}"
                );
                // Thin: the detector-weighted mean of μ (first order in x).
                let (mut wmu, mut w) = (0.0, 0.0);
                for (e, n) in s.lines() {
                    let wt = if integrating { n * e } else { n };
                    wmu += wt * 0.1 * m.mu_rho.at(e).unwrap() * rho;
                    w += wt;
                }
                let x0 = thicknesses[0];
                let thin = reference_line_integral(&s, &m.mu_rho, rho * x0, integrating) / x0;
                assert!(
                    thin < wmu / w && thin > 0.9 * wmu / w,
                    "{name} {sname}: {thin}"
                );
            }
        }
    }
    eprintln!("beam hardening, 64 bins f32 vs every line f64: worst relative error {worst:.2e}");
    // Convergence with the number of bins, 120 kVp behind 300 mm of water and 40 mm of Al.
    let s = Spectrum::builtin("120kVp").unwrap();
    let d = Detector::ideal(DetectorKind::EnergyIntegrating);
    for (name, x) in [("water", 300.0), ("aluminium", 40.0)] {
        let m = Material::builtin(name).unwrap();
        let l = m.nominal_density_g_cm3 * x;
        let want = reference_line_integral(&s, &m.mu_rho, l, true);
        let err = |b: usize| {
            let bins = Bins::new(&s, &d, &[&m.mu_rho], b).unwrap();
            (bins.line_integral(&[l, 0.0, 0.0, 0.0]) - want).abs() / want
        };
        let e: Vec<f64> = [8, 16, 32, 64, 128].iter().map(|&b| err(b)).collect();
        assert!(e.windows(2).all(|w| w[1] < w[0]), "{name}: {e:?}");
        let shown: Vec<String> = e.iter().map(|v| format!("{v:.1e}")).collect();
        eprintln!("{name} {x} mm, 120 kVp: relative error by 8..128 bins {shown:?}");
    }
}

/// Water's μ/ρ = 0.194 cm²/g, so μ = 0.0194 /mm at 1 g/cm³: the energy of today's default
/// `mu_water_per_mm`, by bisection on the shipped table (it falls monotonically there).
fn energy_of_default_mu_water(water: &MuTable) -> f64 {
    let target = 10.0 * crate::scene::MU_WATER_PER_MM as f64;
    let (mut a, mut b) = (50.0, 100.0);
    for _ in 0..80 {
        let m = 0.5 * (a + b);
        if water.at(m).unwrap() > target {
            a = m
        } else {
            b = m
        }
    }
    0.5 * (a + b)
}

/// The monochromatic limit: one bin at the energy where water's μ is today's default, one
/// material with density 1 + HU/1000, integrated by the renderer's own march (the simulated
/// backend runs the kernels' CPU mirrors) and passed through the f32 bin loop, equals the
/// default graph's image (HuToMu + the same march) to f32 rounding; and the float64 chain
/// (`line_integrals` x the bin coefficient) equals `reference::trilinear` of the HuToMu volume.
#[test]
fn monochromatic_limit_is_todays_line_integral() {
    let hu = Arc::new(crate::phantom::thorax([40, 40, 32]));
    let view = ConeBeam {
        dim: [24, 20],
        gantry_angle_deg: 30.0,
        ..ConeBeam::default()
    };
    let p = view.projection();
    let exec = crate::open_simulated(vec![crate::engine::backend::sim::SimDevice::cpu("sim")]);
    let render = |graph: &str, volume: Arc<Volume>| {
        let g = Arc::new(crate::parse_graph("g", graph).unwrap());
        crate::Renderer::new(&exec, g, volume, [p.rows, p.cols])
            .unwrap()
            .render(&p)
            .unwrap()
    };
    let today = render(crate::DEFAULT_GRAPH, hu.clone());

    let water = Material::builtin("water").unwrap();
    let e0 = energy_of_default_mu_water(&water.mu_rho);
    let bins = Bins::new(
        &Spectrum::monochromatic(e0).unwrap(),
        &Detector::ideal(DetectorKind::EnergyIntegrating),
        &[&water.mu_rho],
        64,
    )
    .unwrap();
    assert!((bins.coeffs[0][0] - crate::scene::MU_WATER_PER_MM as f64).abs() < 1e-12);
    let mv = materials::from_thresholds(&hu, &[], &DensityModel::linear()).unwrap();
    let march_only = r#"(version: 1, nodes: {
        "split": Decompose(bricks_per_device: 1),
        "march": RayMarch(model: Trilinear, step_voxels: 0.5),
        "sum": Composite(),
    }, edges: [("split", "march"), ("march", "sum")])"#;
    let density_lines = render(march_only, Arc::new(mv.channel(0)));
    let table = bins.to_f32();
    let mut worst: f64 = 0.0;
    let peak = today.max() as f64;
    assert!(peak > 1.0, "the thorax attenuates: {peak}");
    for r in 0..p.rows {
        for c in 0..p.cols {
            let got = table.line_integral([density_lines.at(r, c), 0.0, 0.0, 0.0]) as f64;
            let want = today.at(r, c) as f64;
            worst = worst.max((got - want).abs());
        }
    }
    // Two f32 marches of the same samples, one scaled by 0.0194 per voxel, one after the sum:
    // a few ulp of the peak.
    assert!(worst <= 4e-6 * peak, "worst {worst} of peak {peak}");

    let reference = crate::reference::trilinear(&hu.mu_from_hu(crate::scene::MU_WATER_PER_MM), &p);
    let lines = line_integrals(&mv, &p, LineModel::Trilinear);
    for (l, want) in lines.iter().zip(&reference) {
        let got = bins.line_integral(l);
        assert!(
            (got - want).abs() <= 1e-6 * want.max(1e-3),
            "{got} vs {want}"
        );
    }
    eprintln!("monochromatic limit: worst |physics - today| {worst:.2e} (peak {peak:.3})");
}

/// Three materials: a bone slab behind soft tissue equals, line integral by line integral, the
/// float64 sum over the spectrum of exp(-μ_soft L_soft - μ_bone L_bone).
#[test]
fn mixed_materials_attenuate_as_their_sum() {
    let (air, soft, bone) = (
        Material::builtin("air").unwrap(),
        Material::builtin("soft_tissue").unwrap(),
        Material::builtin("bone_cortical").unwrap(),
    );
    let s = Spectrum::builtin("100kVp").unwrap();
    let d = Detector::ideal(DetectorKind::EnergyIntegrating);
    let mats = [&air.mu_rho, &soft.mu_rho, &bone.mu_rho];
    let table = Bins::new(&s, &d, &mats, 64).unwrap().to_f32();
    let mut worst: f64 = 0.0;
    for (ls, lb) in [
        (0.0, 0.0),
        (100.0, 0.0),
        (0.0, 30.0),
        (180.0, 25.0),
        (300.0, 60.0),
    ] {
        let (mut num, mut den) = (0.0, 0.0);
        for (e, n) in s.lines() {
            let a = 0.1 * (soft.mu_rho.at(e).unwrap() * ls + bone.mu_rho.at(e).unwrap() * lb);
            num += n * e * (-a).exp();
            den += n * e;
        }
        let want = -(num / den).ln();
        let got = table.line_integral([0.0, ls as f32, lb as f32, 0.0]) as f64;
        assert!(
            (got - want).abs() <= 5e-4 * want.max(1e-3),
            "{ls} {lb}: {got} vs {want}"
        );
        worst = worst.max((got - want).abs());
    }
    eprintln!("soft tissue + bone, 64 bins: worst error {worst:.2e}");
}

/// The whole chain on a small image: polychromatic intensity, scatter, noise, back to a line
/// integral; the same seed gives the same image, and with many photons and no scatter it
/// approaches the noiseless image.
#[test]
fn intensity_scatter_noise_chain() {
    let water = Material::builtin("water").unwrap();
    let s = Spectrum::builtin("80kVp").unwrap();
    let table = Bins::new(
        &s,
        &Detector::ideal(DetectorKind::EnergyIntegrating),
        &[&water.mu_rho],
        64,
    )
    .unwrap()
    .to_f32();
    let (rows, cols) = (16, 20);
    let lines: Vec<[f32; 4]> = (0..rows * cols)
        .map(|i| [(i % cols) as f32 * 10.0, 0.0, 0.0, 0.0])
        .collect();
    let clean = table.apply(&lines, Output::LineIntegral);
    let d = scatter::Detector2d {
        rows,
        cols,
        pitch_mm: [2.0, 2.0],
    };
    let run = |seed: u64, photons: f64, with_scatter: bool| {
        let mut i = table.apply(&lines, Output::Intensity);
        if with_scatter {
            Scatter {
                spr: 0.3,
                kernel: ScatterKernel::Gaussian { sigma_mm: 8.0 },
                source: ScatterSource::SingleScatter,
            }
            .add_to(&mut i, &d)
            .unwrap();
        }
        Noise {
            photons_per_pixel: photons,
            electronic_sigma_photons: 2.0,
            seed,
        }
        .apply(&mut i, cols)
        .unwrap();
        transmission::line_integral_of_intensity(&mut i, 0.5 / photons as f32);
        i
    };
    assert_eq!(run(9, 1e4, true), run(9, 1e4, true));
    assert_ne!(run(9, 1e4, true), run(10, 1e4, true));
    // Scatter makes the object look less attenuating (it adds signal).
    let scattered = run(9, 1e12, true);
    assert!(scattered.iter().zip(&clean).skip(1).all(|(a, b)| a < b));
    let precise = run(9, 1e12, false);
    for (a, b) in precise.iter().zip(&clean) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }
}
