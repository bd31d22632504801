//! Polychromatic transmission through M materials, per pixel:
//! I/I0 = Σ_E w(E) exp(-Σ_m 0.1 (μ/ρ)_m(E) L_m) / Σ_E w(E), with L_m the line integral of
//! material m's density in g/cm³·mm (0.1 turns it into g/cm²) and w(E) = S(E) η(E) for a
//! photon-counting detector, S(E) η(E) E for an energy-integrating one.
//!
//! `Bins` holds the spectrum reduced to B bins as per-bin arrays (weight, coefficient per
//! material), the shape the kernel will take; `Bins::exact` keeps one bin per spectrum line, the
//! float64 reference. `BinTable` is the same in f32 with the kernel's loop.

use super::attenuation::MuTable;
use super::error::PhysicsError;
use super::materials::MAX_MATERIALS;
use super::spectrum::Spectrum;

/// How the detector weighs a photon.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DetectorKind {
    /// Each photon weighted by its energy (scintillator flat panels).
    EnergyIntegrating,
    /// Each photon counts 1 (photon-counting detectors above their threshold).
    PhotonCounting,
}

/// The fraction of photons the detector stops, η(E).
#[derive(Clone, Debug, PartialEq)]
pub enum Efficiency {
    /// η = 1.
    Ideal,
    /// η = 1 - exp(-(μ/ρ)(E) ρt): e.g. CsI (`Material::builtin("csi")`) of 0.6 mm, ρt = 0.27.
    Absorber {
        mu_rho: MuTable,
        areal_density_g_cm2: f64,
    },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Detector {
    pub kind: DetectorKind,
    pub efficiency: Efficiency,
}

impl Detector {
    pub fn ideal(kind: DetectorKind) -> Detector {
        Detector {
            kind,
            efficiency: Efficiency::Ideal,
        }
    }

    /// The weight of one photon of `e_kev`: η(E), times E for an energy-integrating detector.
    pub fn weight(&self, e_kev: f64) -> Result<f64, PhysicsError> {
        let eta = match &self.efficiency {
            Efficiency::Ideal => 1.0,
            Efficiency::Absorber {
                mu_rho,
                areal_density_g_cm2,
            } => 1.0 - (-mu_rho.at_checked(e_kev, "the detector")? * areal_density_g_cm2).exp(),
        };
        Ok(match self.kind {
            DetectorKind::EnergyIntegrating => eta * e_kev,
            DetectorKind::PhotonCounting => eta,
        })
    }
}

/// What the polychromatic op writes per pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Output {
    /// I/I0, 1 in the open field.
    Intensity,
    /// -ln(I/I0): the effective line integral, a drop-in for today's monochromatic output.
    LineIntegral,
}

/// The spectrum as B bins: detector-weighted share of the signal and, per material, the
/// coefficient per g/cm³·mm of line integral (0.1 μ/ρ, 1/mm per g/cm³).
#[derive(Clone, Debug, PartialEq)]
pub struct Bins {
    /// Weighted mean energy of each bin, keV (for reports; the coefficients are what count).
    pub energies_kev: Vec<f64>,
    /// Sum to 1.
    pub weights: Vec<f64>,
    pub coeffs: Vec<[f64; MAX_MATERIALS]>,
}

impl Bins {
    /// `bins` bins of equal width over the spectrum's lines; a bin's coefficient is the
    /// weighted mean of its lines' coefficients (exact for thin objects, and it blends a bin
    /// that straddles an edge rather than picking a side). Empty bins are left out.
    pub fn new(
        spectrum: &Spectrum,
        detector: &Detector,
        materials: &[&MuTable],
        bins: usize,
    ) -> Result<Bins, PhysicsError> {
        if bins == 0 {
            return Err(PhysicsError::field("bins", "0; at least 1"));
        }
        if materials.is_empty() || materials.len() > MAX_MATERIALS {
            return Err(PhysicsError::field(
                "materials",
                format!("{} materials; 1 to {MAX_MATERIALS}", materials.len()),
            ));
        }
        let (lo, hi) = spectrum.range_kev();
        let width = (hi - lo) / bins as f64;
        let mut w = vec![0.0; bins];
        let mut we = vec![0.0; bins];
        let mut wc = vec![[0.0; MAX_MATERIALS]; bins];
        for (e, n) in spectrum.lines() {
            let b = if width > 0.0 {
                (((e - lo) / width) as usize).min(bins - 1)
            } else {
                0
            };
            let wt = n * detector.weight(e)?;
            w[b] += wt;
            we[b] += wt * e;
            for (m, mu) in materials.iter().enumerate() {
                let name = format!("material {m}");
                wc[b][m] += wt * 0.1 * mu.at_checked(e, &name)?;
            }
        }
        let total: f64 = w.iter().sum();
        // Spectra and efficiencies are finite and >= 0, so the total is too.
        if total <= 0.0 {
            return Err(PhysicsError::field(
                "detector",
                "registers none of the spectrum's photons",
            ));
        }
        let mut out = Bins {
            energies_kev: vec![],
            weights: vec![],
            coeffs: vec![],
        };
        for b in 0..bins {
            if w[b] > 0.0 {
                out.energies_kev.push(we[b] / w[b]);
                out.weights.push(w[b] / total);
                out.coeffs.push(wc[b].map(|c| c / w[b]));
            }
        }
        Ok(out)
    }

    /// One bin per spectrum line: the float64 reference, no binning error.
    pub fn exact(
        spectrum: &Spectrum,
        detector: &Detector,
        materials: &[&MuTable],
    ) -> Result<Bins, PhysicsError> {
        let lines = spectrum.lines().count();
        let b = Bins::new(spectrum, detector, materials, lines)?;
        // Equal-width bins may put two lines of an uneven user grid in one bin: then bin by line.
        if b.weights.len() == lines {
            return Ok(b);
        }
        let mut parts = Vec::with_capacity(lines);
        for (e, n) in spectrum.lines() {
            let one = Spectrum::monochromatic(e)?;
            let part = Bins::new(&one, detector, materials, 1)?;
            parts.push((n * detector.weight(e)?, part));
        }
        let total: f64 = parts.iter().map(|p| p.0).sum();
        Ok(Bins {
            energies_kev: parts.iter().map(|p| p.1.energies_kev[0]).collect(),
            weights: parts.iter().map(|p| p.0 / total).collect(),
            coeffs: parts.iter().map(|p| p.1.coeffs[0]).collect(),
        })
    }

    /// -ln(I/I0) for the line integrals `l` (g/cm³·mm per material), in float64. Factored by
    /// the least attenuated bin so that nothing underflows however thick the object.
    pub fn line_integral(&self, l: &[f64; MAX_MATERIALS]) -> f64 {
        let att = |c: &[f64; MAX_MATERIALS]| c.iter().zip(l).map(|(c, l)| c * l).sum::<f64>();
        let a_min = self.coeffs.iter().map(att).fold(f64::INFINITY, f64::min);
        let s: f64 = self
            .weights
            .iter()
            .zip(&self.coeffs)
            .map(|(w, c)| w * (a_min - att(c)).exp())
            .sum();
        a_min - s.ln()
    }

    pub fn to_f32(&self) -> BinTable {
        let weights: Vec<f32> = self.weights.iter().map(|&w| w as f32).collect();
        let mut total = 0f32;
        for w in &weights {
            total += w;
        }
        BinTable {
            weights,
            coeffs: self.coeffs.iter().map(|c| c.map(|v| v as f32)).collect(),
            total,
        }
    }
}

/// `Bins` in f32, as the kernel receives them: two arrays, B weights and B float4 coefficients,
/// and the weights' f32 sum (rounded as the kernel's loop rounds it, so the open field reads
/// exactly 0).
#[derive(Clone, Debug, PartialEq)]
pub struct BinTable {
    pub weights: Vec<f32>,
    pub coeffs: Vec<[f32; 4]>,
    pub total: f32,
}

impl BinTable {
    /// -ln(I/I0) of one pixel, as the kernel computes it: one pass for the least attenuated bin
    /// (B dot products of float4), one for the weighted sum (B more and B exp).
    pub fn line_integral(&self, l: [f32; 4]) -> f32 {
        let att = |c: &[f32; 4]| c[0] * l[0] + c[1] * l[1] + c[2] * l[2] + c[3] * l[3];
        let mut a_min = f32::INFINITY;
        for c in &self.coeffs {
            a_min = a_min.min(att(c));
        }
        let mut s = 0f32;
        for (w, c) in self.weights.iter().zip(&self.coeffs) {
            s += w * (a_min - att(c)).exp();
        }
        a_min - (s / self.total).ln()
    }

    /// Per pixel, the output for the line integrals of every pixel.
    pub fn apply(&self, lines: &[[f32; 4]], output: Output) -> Vec<f32> {
        lines
            .iter()
            .map(|&l| {
                let v = self.line_integral(l);
                match output {
                    Output::LineIntegral => v,
                    Output::Intensity => (-v).exp(),
                }
            })
            .collect()
    }
}

/// -ln(I/I0) of an intensity image (after scatter and noise), with counts of less than
/// `floor` (relative to the open field) read as `floor` so an empty pixel stays finite.
pub fn line_integral_of_intensity(intensity: &mut [f32], floor: f32) {
    for v in intensity {
        *v = -(v.max(floor)).ln();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::attenuation::Material;

    fn table(name: &str) -> MuTable {
        Material::builtin(name).unwrap().mu_rho
    }

    /// The f32 kernel loop against float64 over the same 64 bins, for 3 materials over line
    /// integrals from 0 to beyond any patient (up to 400 mm of bone at 1.9 g/cm³) and every
    /// spectrum. The bound follows from f32 rounding: the attenuation sums (M products) carry a
    /// relative error of about (M + 1) ε, the minimum's and each bin's both, and the sum of B
    /// terms and the log add (B + 4) ε; the measured worst case is printed.
    #[test]
    fn f32_kernel_loop_is_within_its_rounding_bound() {
        let (air, soft, bone) = (table("air"), table("soft_tissue"), table("bone_cortical"));
        let mats = [&air, &soft, &bone];
        let eps = f32::EPSILON as f64;
        let (mut worst, mut worst_abs, mut worst_rel): (f64, f64, f64) = (0.0, 0.0, 0.0);
        for name in ["60kVp", "80kVp", "100kVp", "120kVp"] {
            let s = Spectrum::builtin(name).unwrap();
            for kind in [
                DetectorKind::EnergyIntegrating,
                DetectorKind::PhotonCounting,
            ] {
                let bins = Bins::new(&s, &Detector::ideal(kind), &mats, 64).unwrap();
                let t = bins.to_f32();
                for i in 0..400 {
                    let f = i as f64;
                    let l = [
                        (f * 0.37) % 1.3,
                        (f * 7.7) % 400.0,
                        (f * f * 0.19) % 760.0,
                        0.0,
                    ];
                    let l32 = l.map(|v| v as f32);
                    // The f64 reference of the f32 inputs, so only the arithmetic differs.
                    let exact = bins.line_integral(&l32.map(|v| v as f64));
                    let got = t.line_integral(l32) as f64;
                    let a_max = bins
                        .coeffs
                        .iter()
                        .map(|c| c.iter().zip(&l).map(|(c, l)| c * l).sum::<f64>())
                        .fold(0.0, f64::max);
                    let bound = 3.0 * 4.0 * eps * a_max + (64.0 + 4.0) * eps;
                    let err = (got - exact).abs();
                    assert!(
                        err <= bound,
                        "{name} {l:?}: {got} vs {exact}, bound {bound}"
                    );
                    worst = worst.max(err / bound);
                    worst_abs = worst_abs.max(err);
                    if exact > 1e-2 {
                        worst_rel = worst_rel.max(err / exact);
                    }
                }
            }
        }
        eprintln!(
            "f32 vs f64 over 64 bins: worst {worst:.3} of the bound, {worst_abs:.2e} absolute, \
             {worst_rel:.2e} relative"
        );
    }

    /// One bin is Beer-Lambert at that bin's coefficient, whatever the detector.
    #[test]
    fn one_line_is_beer_lambert() {
        let w = table("water");
        let s = Spectrum::monochromatic(60.0).unwrap();
        for kind in [
            DetectorKind::EnergyIntegrating,
            DetectorKind::PhotonCounting,
        ] {
            let b = Bins::new(&s, &Detector::ideal(kind), &[&w], 64).unwrap();
            assert_eq!(b.weights, vec![1.0]);
            let l = [200.0, 0.0, 0.0, 0.0];
            let expected = 0.1 * w.at(60.0).unwrap() * 200.0;
            assert!((b.line_integral(&l) - expected).abs() < 1e-12);
            assert!((b.to_f32().line_integral(l.map(|v| v as f32)) as f64 - expected).abs() < 1e-5);
        }
    }

    /// An energy-integrating detector weighs the hard end of the spectrum more, so it sees less
    /// attenuation than a photon-counting one; 0.6 mm of CsI stops nearly all photons below
    /// 60 keV and fewer above, so it weighs the soft end more than an ideal absorber and sees
    /// more attenuation.
    #[test]
    fn detector_weighting_orders_the_attenuation() {
        let w = table("water");
        let s = Spectrum::builtin("120kVp").unwrap();
        let l = [200.0, 0.0, 0.0, 0.0];
        let of = |d: Detector| Bins::exact(&s, &d, &[&w]).unwrap().line_integral(&l);
        let integrating = of(Detector::ideal(DetectorKind::EnergyIntegrating));
        let counting = of(Detector::ideal(DetectorKind::PhotonCounting));
        assert!(integrating < counting, "{integrating} vs {counting}");
        let csi = Detector {
            kind: DetectorKind::EnergyIntegrating,
            efficiency: Efficiency::Absorber {
                mu_rho: table("csi"),
                areal_density_g_cm2: 0.6 * 0.1 * 4.51,
            },
        };
        let thin = of(csi);
        assert!(thin > integrating, "{thin} vs {integrating}");
        assert!(thin < counting, "{thin} vs {counting}");
    }

    #[test]
    fn bad_bins_are_refused() {
        let w = table("water");
        let s = Spectrum::builtin("80kVp").unwrap();
        let d = Detector::ideal(DetectorKind::EnergyIntegrating);
        assert_eq!(
            Bins::new(&s, &d, &[&w], 0).unwrap_err().to_string(),
            "`bins`: 0; at least 1"
        );
        assert_eq!(
            Bins::new(&s, &d, &[&w; 5], 8).unwrap_err().to_string(),
            "`materials`: 5 materials; 1 to 4"
        );
        let short = MuTable::parse("20,1\n50,0.5\n", "short.csv").unwrap();
        assert_eq!(
            Bins::new(&s, &d, &[&w, &short], 8).unwrap_err().to_string(),
            "`energy_kev`: 10.75 keV is outside the table of material 1 (20 to 50 keV)"
        );
    }

    #[test]
    fn intensity_and_line_integral_outputs_agree() {
        let w = table("water");
        let s = Spectrum::builtin("80kVp").unwrap();
        let d = Detector::ideal(DetectorKind::EnergyIntegrating);
        let t = Bins::new(&s, &d, &[&w], 64).unwrap().to_f32();
        let lines = [[0.0f32; 4], [50.0, 0.0, 0.0, 0.0], [300.0, 0.0, 0.0, 0.0]];
        let li = t.apply(&lines, Output::LineIntegral);
        let mut i = t.apply(&lines, Output::Intensity);
        assert_eq!(li[0], 0.0);
        assert_eq!(i[0], 1.0);
        line_integral_of_intensity(&mut i, 1e-30);
        for (a, b) in li.iter().zip(&i) {
            assert!((a - b).abs() < 1e-5 * a.max(1.0), "{a} vs {b}");
        }
        let mut dark = [0.0f32, -0.5];
        line_integral_of_intensity(&mut dark, 1e-3);
        assert_eq!(dark, [-(1e-3f32).ln(); 2]);
    }
}
