//! A scatter estimate by kernel superposition: S = SPR · (q ⊗ k) / (1 ⊗ k) on the detector,
//! added to the primary P (I/I0) before noise.
//!
//! `q` is the scatter source: the primary itself (`Primary`: S/P = SPR under any uniform field),
//! or `SingleScatter`, q = P ln(1/P), the first-order single-scatter amplitude (scatter made
//! along a ray grows with its attenuation p = ln(1/P) and leaves attenuated like the primary),
//! so that SPR = `spr` · p behind a uniform slab and no scatter reaches the open field (after
//! Ohnesorge, von der Haar & Schaller, Eur Radiol 9 (1999) 563, with the amplitude's exponent 1).
//! `k` is a normalised Gaussian or 2D exponential e^{-r/λ} kernel in detector millimetres;
//! dividing by 1 ⊗ k keeps a uniform field's ratio exact up to the detector's edges (where the
//! kernel would otherwise fall off the image).
//!
//! The width is a length on the detector plane (`sigma_mm`; `drr render --scatter-sigma-mm`,
//! converted with the pixel pitch, or `--scatter-sigma` in pixels): one calibrated width gives
//! the same veil at any detector resolution (tested), but it belongs to one geometry, since the
//! spread of scattered photons on the detector grows with the air gap.
//!
//! Limits, plainly: one kernel for the whole image (no dependence on object thickness, energy,
//! air gap or field size beyond what q carries), no anti-scatter grid, no scatter from outside
//! the detector's footprint; `spr` must be calibrated (Monte Carlo or a measurement) for the
//! geometry. It gives scatter's low-frequency veil and contrast loss, not its structure; it is
//! no substitute for Monte Carlo.

use rustfft::FftPlanner;
use rustfft::num_complex::Complex;

use super::error::PhysicsError;

/// The width (σ) of the scatter kernel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ScatterWidth {
    /// In detector pixels.
    Pixels(f32),
    /// In mm at the detector plane, converted with the detector's pixel pitch (rows, columns;
    /// mm). The kernel is one Gaussian in pixels: the pixels must be square.
    DetectorMm {
        sigma_mm: f32,
        pixel_pitch_mm: [f64; 2],
    },
}

/// Largest scatter width in pixels (the `Scatter` op's bound).
const MAX_SCATTER_SIGMA_PX: f64 = 200.0;

impl ScatterWidth {
    /// The kernel's width in detector pixels, checked (0 to 200 pixels).
    pub fn pixels(&self) -> Result<f32, PhysicsError> {
        let bad = |field, m: String| Err(PhysicsError::field(field, m));
        let px = match *self {
            ScatterWidth::Pixels(px) => px as f64,
            ScatterWidth::DetectorMm {
                sigma_mm,
                pixel_pitch_mm: [pr, pc],
            } => {
                if !(pr.is_finite() && pc.is_finite() && pr > 0.0 && pc > 0.0) {
                    return bad("pixel_pitch_mm", format!("{pr} x {pc} mm must be positive"));
                }
                if (pr - pc).abs() > 1e-6 * pr.max(pc) {
                    return bad(
                        "scatter_sigma_mm",
                        format!(
                            "needs square pixels (these are {pr} x {pc} mm): the kernel is one \
                             Gaussian in pixels; give its width in pixels instead"
                        ),
                    );
                }
                if !(sigma_mm.is_finite() && sigma_mm > 0.0) {
                    return bad(
                        "scatter_sigma_mm",
                        format!("{sigma_mm} mm must be greater than 0"),
                    );
                }
                let px = sigma_mm as f64 / pr;
                if px > MAX_SCATTER_SIGMA_PX {
                    return bad(
                        "scatter_sigma_mm",
                        format!(
                            "{sigma_mm} mm is {px:.1} pixels of {pr} mm; at most \
                             {MAX_SCATTER_SIGMA_PX} pixels"
                        ),
                    );
                }
                px
            }
        };
        if !(px.is_finite() && px > 0.0 && px <= MAX_SCATTER_SIGMA_PX) {
            return bad(
                "scatter_sigma",
                format!("{px} pixels must be greater than 0 and at most {MAX_SCATTER_SIGMA_PX}"),
            );
        }
        Ok(px as f32)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ScatterKernel {
    /// exp(-r²/2σ²), truncated at 4σ.
    Gaussian { sigma_mm: f64 },
    /// exp(-r/λ), truncated at 8λ.
    Exponential { length_mm: f64 },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScatterSource {
    Primary,
    SingleScatter,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scatter {
    pub spr: f64,
    pub kernel: ScatterKernel,
    pub source: ScatterSource,
}

impl ScatterKernel {
    fn radius_mm(&self) -> f64 {
        match *self {
            ScatterKernel::Gaussian { sigma_mm } => 4.0 * sigma_mm,
            ScatterKernel::Exponential { length_mm } => 8.0 * length_mm,
        }
    }
    fn at(&self, r_mm: f64) -> f64 {
        if r_mm > self.radius_mm() {
            return 0.0;
        }
        match *self {
            ScatterKernel::Gaussian { sigma_mm } => (-0.5 * (r_mm / sigma_mm).powi(2)).exp(),
            ScatterKernel::Exponential { length_mm } => (-r_mm / length_mm).exp(),
        }
    }
}

/// The image's layout on the detector.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detector2d {
    pub rows: usize,
    pub cols: usize,
    /// Pixel pitch along rows and columns, mm.
    pub pitch_mm: [f64; 2],
}

impl Scatter {
    /// The options, and an image of `pixels` that fills the detector.
    pub fn check(&self, d: &Detector2d, pixels: usize) -> Result<(), PhysicsError> {
        if pixels != d.rows * d.cols || pixels == 0 {
            return Err(PhysicsError::field(
                "rows",
                format!("{pixels} pixels for {} x {}", d.rows, d.cols),
            ));
        }
        if !(self.spr.is_finite() && self.spr >= 0.0) {
            return Err(PhysicsError::field(
                "spr",
                format!("{} must be >= 0", self.spr),
            ));
        }
        let (name, v) = match self.kernel {
            ScatterKernel::Gaussian { sigma_mm } => ("sigma_mm", sigma_mm),
            ScatterKernel::Exponential { length_mm } => ("length_mm", length_mm),
        };
        if !(v.is_finite() && v > 0.0) {
            return Err(PhysicsError::field(name, format!("{v} must be positive")));
        }
        if d.pitch_mm.iter().any(|p| !(p.is_finite() && *p > 0.0)) {
            return Err(PhysicsError::field(
                "pitch_mm",
                format!("{:?} must be positive", d.pitch_mm),
            ));
        }
        Ok(())
    }

    /// The source term q of each pixel.
    fn source_of(&self, p: f32) -> f64 {
        let p = (p as f64).max(0.0);
        match self.source {
            ScatterSource::Primary => p,
            ScatterSource::SingleScatter if p > 0.0 => p * (-p.ln()).max(0.0),
            ScatterSource::SingleScatter => 0.0,
        }
    }

    /// Half-sizes of the truncated kernel in pixels, capped where the image ends.
    fn half(&self, d: &Detector2d) -> [usize; 2] {
        let r = self.kernel.radius_mm();
        [0, 1].map(|a| {
            let n = [d.rows, d.cols][a];
            ((r / d.pitch_mm[a]).ceil() as usize).min(n.saturating_sub(1))
        })
    }

    /// The scatter image S for the primary P (I/I0, row-major), by FFT convolution.
    pub fn estimate(&self, primary: &[f32], d: &Detector2d) -> Result<Vec<f32>, PhysicsError> {
        self.check(d, primary.len())?;
        let (rows, cols) = (d.rows, d.cols);
        let [hr, hc] = self.half(d);
        // Linear (not circular) convolution: the padding exceeds the kernel's reach.
        let (nr, nc) = (rows + hr, cols + hc);
        let mut planner = FftPlanner::<f64>::new();
        let fft2 = |data: &mut Vec<Complex<f64>>, inverse: bool, planner: &mut FftPlanner<f64>| {
            let (fr, fc) = if inverse {
                (planner.plan_fft_inverse(nr), planner.plan_fft_inverse(nc))
            } else {
                (planner.plan_fft_forward(nr), planner.plan_fft_forward(nc))
            };
            fc.process(data); // every row (length nc)
            let mut t = vec![Complex::default(); nr * nc];
            for r in 0..nr {
                for c in 0..nc {
                    t[c * nr + r] = data[r * nc + c];
                }
            }
            fr.process(&mut t); // every column
            for r in 0..nr {
                for c in 0..nc {
                    data[r * nc + c] = t[c * nr + r];
                }
            }
        };
        let mut kernel = vec![Complex::default(); nr * nc];
        for dr in -(hr as i64)..=hr as i64 {
            for dc in -(hc as i64)..=hc as i64 {
                let r_mm = ((dr as f64 * d.pitch_mm[0]).powi(2)
                    + (dc as f64 * d.pitch_mm[1]).powi(2))
                .sqrt();
                let (i, j) = (
                    dr.rem_euclid(nr as i64) as usize,
                    dc.rem_euclid(nc as i64) as usize,
                );
                kernel[i * nc + j] = Complex::new(self.kernel.at(r_mm), 0.0);
            }
        }
        let mut q = vec![Complex::default(); nr * nc];
        let mut ones = vec![Complex::default(); nr * nc];
        for r in 0..rows {
            for c in 0..cols {
                q[r * nc + c] = Complex::new(self.source_of(primary[r * cols + c]), 0.0);
                ones[r * nc + c] = Complex::new(1.0, 0.0);
            }
        }
        fft2(&mut kernel, false, &mut planner);
        fft2(&mut q, false, &mut planner);
        fft2(&mut ones, false, &mut planner);
        for ((a, b), k) in q.iter_mut().zip(ones.iter_mut()).zip(&kernel) {
            *a *= k;
            *b *= k;
        }
        fft2(&mut q, true, &mut planner);
        fft2(&mut ones, true, &mut planner);
        let mut out = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            for c in 0..cols {
                let (num, den) = (q[r * nc + c].re, ones[r * nc + c].re);
                out.push((self.spr * (num / den).max(0.0)) as f32);
            }
        }
        Ok(out)
    }

    /// Adds the scatter estimate to the primary in place: the detector sees P + S.
    pub fn add_to(&self, image: &mut [f32], d: &Detector2d) -> Result<(), PhysicsError> {
        let s = self.estimate(image, d)?;
        image.iter_mut().zip(s).for_each(|(p, s)| *p += s);
        Ok(())
    }

    /// The same estimate by direct summation, O(pixels x kernel): the test oracle.
    pub fn estimate_direct(
        &self,
        primary: &[f32],
        d: &Detector2d,
    ) -> Result<Vec<f32>, PhysicsError> {
        self.check(d, primary.len())?;
        let [hr, hc] = self.half(d);
        let (rows, cols) = (d.rows as i64, d.cols as i64);
        let mut out = Vec::with_capacity(primary.len());
        for r in 0..rows {
            for c in 0..cols {
                let (mut num, mut den) = (0.0, 0.0);
                for dr in -(hr as i64)..=hr as i64 {
                    for dc in -(hc as i64)..=hc as i64 {
                        let (i, j) = (r - dr, c - dc);
                        if i < 0 || j < 0 || i >= rows || j >= cols {
                            continue;
                        }
                        let k = self.kernel.at(((dr as f64 * d.pitch_mm[0]).powi(2)
                            + (dc as f64 * d.pitch_mm[1]).powi(2))
                        .sqrt());
                        num += k * self.source_of(primary[(i * cols + j) as usize]);
                        den += k;
                    }
                }
                out.push((self.spr * num / den) as f32);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const D: Detector2d = Detector2d {
        rows: 24,
        cols: 31,
        pitch_mm: [1.5, 1.0],
    };

    fn scatter(kernel: ScatterKernel, source: ScatterSource) -> Scatter {
        Scatter {
            spr: 0.8,
            kernel,
            source,
        }
    }

    const KERNELS: [ScatterKernel; 2] = [
        ScatterKernel::Gaussian { sigma_mm: 6.0 },
        ScatterKernel::Exponential { length_mm: 3.0 },
    ];

    /// Under a uniform primary the ratio is exact everywhere, the image's edges included.
    #[test]
    fn uniform_fields_have_the_stated_ratio() {
        let t = 0.3f32;
        let p = vec![t; D.rows * D.cols];
        for k in KERNELS {
            let s = scatter(k, ScatterSource::Primary).estimate(&p, &D).unwrap();
            assert!(s.iter().all(|&v| (v - 0.8 * t).abs() < 1e-6), "{k:?}");
            let s = scatter(k, ScatterSource::SingleScatter)
                .estimate(&p, &D)
                .unwrap();
            let want = 0.8 * t * -(t.ln());
            assert!(s.iter().all(|&v| (v - want).abs() < 1e-6), "{k:?}");
            let open = vec![1.0f32; D.rows * D.cols];
            let s = scatter(k, ScatterSource::SingleScatter)
                .estimate(&open, &D)
                .unwrap();
            assert!(s.iter().all(|&v| v.abs() < 1e-7), "{k:?}");
        }
    }

    /// The FFT convolution equals direct summation on a structured image, anisotropic pixels.
    #[test]
    fn fft_equals_direct_convolution() {
        let p: Vec<f32> = (0..D.rows * D.cols)
            .map(|i| {
                let (r, c) = ((i / D.cols) as f32, (i % D.cols) as f32);
                0.05 + 0.9 * (0.5 + 0.5 * (r * 0.7).sin() * (c * 0.3).cos())
            })
            .collect();
        for k in KERNELS {
            for src in [ScatterSource::Primary, ScatterSource::SingleScatter] {
                let sc = scatter(k, src);
                let fft = sc.estimate(&p, &D).unwrap();
                let direct = sc.estimate_direct(&p, &D).unwrap();
                let worst = fft
                    .iter()
                    .zip(&direct)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(worst < 1e-6, "{k:?} {src:?}: {worst}");
            }
        }
    }

    /// One source pixel far from the edges spreads SPR times its q over the image: the kernel
    /// is normalised. (Far: every pixel it reaches sees its whole kernel inside the image, or
    /// the division by 1 ⊗ k there would raise its share.)
    #[test]
    fn an_impulse_spreads_spr_times_its_source() {
        let d = Detector2d {
            rows: 101,
            cols: 101,
            pitch_mm: [1.0, 1.0],
        };
        let mut p = vec![0f32; 101 * 101];
        p[50 * 101 + 50] = 1.0;
        for k in [
            ScatterKernel::Gaussian { sigma_mm: 5.0 },
            ScatterKernel::Exponential { length_mm: 3.0 },
        ] {
            let s = scatter(k, ScatterSource::Primary).estimate(&p, &d).unwrap();
            let total: f64 = s.iter().map(|&v| v as f64).sum();
            assert!((total - 0.8).abs() < 1e-5, "{k:?}: {total}");
        }
    }

    /// A width in mm is that many pixels of the pitch; pixels must be square and the kernel at
    /// most 200 pixels wide.
    #[test]
    fn widths_in_mm_become_pixels() {
        let mm = |sigma_mm, pixel_pitch_mm| ScatterWidth::DetectorMm {
            sigma_mm,
            pixel_pitch_mm,
        };
        assert_eq!(mm(40.0, [12.5, 12.5]).pixels(), Ok(3.2));
        assert_eq!(ScatterWidth::Pixels(3.2).pixels(), Ok(3.2));
        let e = |w: ScatterWidth| w.pixels().unwrap_err().to_string();
        assert_eq!(
            e(mm(40.0, [0.5, 0.6])),
            "`scatter_sigma_mm`: needs square pixels (these are 0.5 x 0.6 mm): the kernel is one \
             Gaussian in pixels; give its width in pixels instead"
        );
        assert_eq!(
            e(mm(300.0, [1.0, 1.0])),
            "`scatter_sigma_mm`: 300 mm is 300.0 pixels of 1 mm; at most 200 pixels"
        );
        assert_eq!(
            e(ScatterWidth::Pixels(0.0)),
            "`scatter_sigma`: 0 pixels must be greater than 0 and at most 200"
        );
    }

    #[test]
    fn bad_scatter_is_refused() {
        let p = vec![0.5f32; D.rows * D.cols];
        let err = |s: Scatter, d: &Detector2d| s.estimate(&p, d).unwrap_err().to_string();
        let ok = scatter(KERNELS[0], ScatterSource::Primary);
        assert_eq!(
            err(Scatter { spr: -1.0, ..ok }, &D),
            "`spr`: -1 must be >= 0"
        );
        assert_eq!(
            err(
                Scatter {
                    kernel: ScatterKernel::Exponential { length_mm: 0.0 },
                    ..ok
                },
                &D
            ),
            "`length_mm`: 0 must be positive"
        );
        let wrong = Detector2d { rows: 5, ..D };
        assert_eq!(err(ok, &wrong), "`rows`: 744 pixels for 5 x 31");
        let empty = Detector2d {
            rows: 3,
            cols: 0,
            ..D
        };
        assert_eq!(
            ok.estimate(&[], &empty).unwrap_err().to_string(),
            "`rows`: 0 pixels for 3 x 0"
        );
    }
}
