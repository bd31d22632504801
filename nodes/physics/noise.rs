//! Quantum and electronic noise on an intensity image (I/I0, 1 in the open field).
//!
//! A pixel that would count N0 photons in the open field counts k ~ Poisson(N0 I/I0) behind the
//! object, plus Gaussian electronic noise of σ_e (in photons), and reads k / N0.
//!
//! Reproducible on every device: the draws of pixel i (its row-major index) come from
//! Philox4x32-10 (Salmon et al., SC'11, "Parallel random numbers: as easy as 1, 2, 3"), a
//! counter-based generator keyed by the seed, at counters (i, j, stream, 0): the image depends
//! on the seed and the pixel alone, not on threads, tiles or devices. kernels/physics.cl `noise`
//! runs the same steps in double precision; the two agree unless a libm's `log`, `exp`, `sqrt`
//! or `cos` rounds differently in the last bit of a double and that bit decides a rejection or
//! an f32 rounding (about 1e-9 per pixel).
//!
//! The Poisson sampler is inversion of the CDF for λ < 10 and Hörmann's transformed rejection
//! with squeeze (PTRS; Insurance: Math Econ 12 (1993) 39, as numpy's legacy generator) above,
//! both exact; the normal deviate is Box-Muller.
//!
//! Limits: the energy-integrating signal of a polychromatic beam is a compound Poisson sum
//! whose variance exceeds the photon count's (Swank factor); this draws photon counts only.
//! Pixels are independent (no detector blur correlating the noise).

use super::error::PhysicsError;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Noise {
    /// Expected photons per pixel in the open field, N0.
    pub photons_per_pixel: f64,
    /// Electronic noise, standard deviation in photons; 0 for none.
    pub electronic_sigma_photons: f64,
    pub seed: u64,
}

/// Largest N0 accepted: intensities are clamped at 1e3, so λ stays below 1e18, where PTRS's
/// doubles still resolve single counts well enough (k's rounding is below the noise).
pub const MAX_PHOTONS: f64 = 1e15;

impl Noise {
    pub fn check(&self) -> Result<(), PhysicsError> {
        if !(self.photons_per_pixel.is_finite() && self.photons_per_pixel > 0.0) {
            return Err(PhysicsError::field(
                "photons_per_pixel",
                format!("{} must be positive", self.photons_per_pixel),
            ));
        }
        if self.photons_per_pixel > MAX_PHOTONS {
            return Err(PhysicsError::field(
                "photons_per_pixel",
                format!("{} is beyond 1e15", self.photons_per_pixel),
            ));
        }
        if !(self.electronic_sigma_photons.is_finite() && self.electronic_sigma_photons >= 0.0) {
            return Err(PhysicsError::field(
                "electronic_sigma_photons",
                format!("{} must be >= 0", self.electronic_sigma_photons),
            ));
        }
        Ok(())
    }

    /// Replaces each I/I0 of a row-major image `cols` wide by its noisy reading k / N0.
    /// Intensities are clamped to [0, 1e3] first (a scatter estimate may exceed 1, a negative
    /// value has no meaning).
    pub fn apply(&self, intensity: &mut [f32], cols: usize) -> Result<(), PhysicsError> {
        self.check()?;
        if cols == 0 || intensity.len() % cols != 0 {
            return Err(PhysicsError::field(
                "cols",
                format!(
                    "{cols} does not divide the image's {} pixels",
                    intensity.len()
                ),
            ));
        }
        for (i, v) in intensity.iter_mut().enumerate() {
            *v = self.pixel(*v, i as u32);
        }
        Ok(())
    }

    /// The noisy reading of pixel `index` (row-major) at intensity `i_over_i0`; the options
    /// must have passed [`Noise::check`].
    pub fn pixel(&self, i_over_i0: f32, index: u32) -> f32 {
        noisy_pixel(
            i_over_i0,
            index,
            self.seed,
            self.photons_per_pixel,
            self.electronic_sigma_photons,
        )
    }
}

/// The kernel's steps for one pixel (kernels/physics.cl `noise`).
pub fn noisy_pixel(i_over_i0: f32, index: u32, seed: u64, n0: f64, sigma: f64) -> f32 {
    let key = [seed as u32, (seed >> 32) as u32];
    let lambda = n0 * (i_over_i0 as f64).clamp(0.0, 1e3);
    let mut k = poisson(lambda, |j| philox4x32_10([index, j, 0, 0], key));
    if sigma > 0.0 {
        let b = philox4x32_10([index, 0, 1, 0], key);
        let (u1, u2) = (unit(b[0], b[1]), unit(b[2], b[3]));
        k += sigma * ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos());
    }
    (k / n0) as f32
}

/// A double in (0, 1) from 64 random bits: 53 of them, offset by half a step.
pub fn unit(hi: u32, lo: u32) -> f64 {
    let x = (((hi >> 5) as u64) << 26) | (lo >> 6) as u64;
    (x as f64 + 0.5) * (1.0 / 9007199254740992.0)
}

/// Philox4x32 with 10 rounds: the block of `counter` under `key` (Random123's philox4x32_R).
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    const M0: u64 = 0xD251_1F53;
    const M1: u64 = 0xCD9E_8D57;
    const W0: u32 = 0x9E37_79B9;
    const W1: u32 = 0xBB67_AE85;
    let (mut c, mut k) = (counter, key);
    for round in 0..10 {
        if round > 0 {
            k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
        }
        let p0 = M0 * c[0] as u64;
        let p1 = M1 * c[2] as u64;
        c = [
            ((p1 >> 32) as u32) ^ c[1] ^ k[0],
            p1 as u32,
            ((p0 >> 32) as u32) ^ c[3] ^ k[1],
            p0 as u32,
        ];
    }
    c
}

/// λ below this: inversion; at or above: PTRS (which needs λ >= 10).
const INVERSION_BELOW: f64 = 10.0;

/// A Poisson(λ) count; `block(j)` is the j-th block of random bits (two uniforms each).
fn poisson(lambda: f64, block: impl Fn(u32) -> [u32; 4]) -> f64 {
    if lambda <= 0.0 {
        return 0.0;
    }
    if lambda < INVERSION_BELOW {
        // P(k) = e^-λ λ^k / k!, summed until it passes u; the cap is beyond any λ < 10 draw
        // rounding could reach (P(k > 60) < 1e-30).
        let b = block(0);
        let u = unit(b[0], b[1]);
        let mut p = (-lambda).exp();
        let mut f = p;
        let mut k = 0.0;
        while u > f && k < 100.0 {
            k += 1.0;
            p *= lambda / k;
            f += p;
        }
        return k;
    }
    let slam = lambda.sqrt();
    let loglam = lambda.ln();
    let b = 0.931 + 2.53 * slam;
    let a = -0.059 + 0.02483 * b;
    let invalpha = 1.1239 + 1.1328 / (b - 3.4);
    let vr = 0.9277 - 3.6224 / (b - 2.0);
    // Each try takes one block; the acceptance rate is above 0.9, so 2^31 tries never run out.
    let mut j = 0u32;
    loop {
        let r = block(j);
        j = j.wrapping_add(1);
        let u = unit(r[0], r[1]) - 0.5;
        let v = unit(r[2], r[3]);
        let us = 0.5 - u.abs();
        let k = ((2.0 * a / us + b) * u + lambda + 0.43).floor();
        if us >= 0.07 && v <= vr {
            return k;
        }
        if k < 0.0 || (us < 0.013 && v > us) {
            continue;
        }
        let lhs = v.ln() + invalpha.ln() - (a / (us * us) + b).ln();
        if lhs <= -lambda + k * loglam - log_gamma(k + 1.0) {
            return k;
        }
    }
}

/// ln Γ(x) for x >= 1 (numpy's `random_loggam`: a Stirling series, shifted up to 7 for small x).
fn log_gamma(x: f64) -> f64 {
    const A: [f64; 10] = [
        8.333333333333333e-02,
        -2.777777777777778e-03,
        7.936507936507937e-04,
        -5.952380952380952e-04,
        8.417508417508418e-04,
        -1.917526917526918e-03,
        6.41025641025641e-03,
        -2.955065359477124e-02,
        1.796443723688307e-01,
        -1.39243221690590e+00,
    ];
    if x == 1.0 || x == 2.0 {
        return 0.0;
    }
    let (mut x0, n) = if x <= 7.0 {
        let n = (7.0 - x) as i64;
        (x + n as f64, n)
    } else {
        (x, 0)
    };
    let x2 = 1.0 / (x0 * x0);
    let mut gl0 = A[9];
    for k in (0..9).rev() {
        gl0 *= x2;
        gl0 += A[k];
    }
    let mut gl = gl0 / x0 + 0.5 * std::f64::consts::TAU.ln() + (x0 - 0.5) * x0.ln() - x0;
    for _ in 0..n {
        gl -= (x0 - 1.0).ln();
        x0 -= 1.0;
    }
    gl
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noisy(image: &[f32], cols: usize, n0: f64, sigma: f64, seed: u64) -> Vec<f32> {
        let mut v = image.to_vec();
        Noise {
            photons_per_pixel: n0,
            electronic_sigma_photons: sigma,
            seed,
        }
        .apply(&mut v, cols)
        .unwrap();
        v
    }

    /// Random123's known-answer vectors for philox4x32-10 (kat_vectors).
    #[test]
    fn philox_matches_random123() {
        assert_eq!(
            philox4x32_10([0; 4], [0; 2]),
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
        );
        assert_eq!(
            philox4x32_10([u32::MAX; 4], [u32::MAX; 2]),
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]
        );
        assert_eq!(
            philox4x32_10(
                [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
                [0xa4093822, 0x299f31d0]
            ),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
        );
    }

    #[test]
    fn log_gamma_is_ln_factorial() {
        let mut f = 0f64;
        for k in 1..40u32 {
            f += (k as f64).ln();
            let got = log_gamma(k as f64 + 1.0);
            assert!((got - f).abs() < 1e-12 * f.max(1.0), "{k}: {got} vs {f}");
        }
    }

    #[test]
    fn same_seed_same_image() {
        let image: Vec<f32> = (0..64 * 48).map(|i| (i % 97) as f32 / 97.0).collect();
        let a = noisy(&image, 64, 1e4, 3.0, 42);
        assert_eq!(a, noisy(&image, 64, 1e4, 3.0, 42));
        let b = noisy(&image, 64, 1e4, 3.0, 43);
        assert!(a.iter().zip(&b).filter(|(x, y)| x != y).count() > 3000);
        // A pixel's draws belong to its index: the same intensities at other pixels differ.
        let tail = noisy(&image[64 * 10..], 64, 1e4, 3.0, 42);
        assert_ne!(tail[..64], a[64 * 10..64 * 11]);
        // Seeds differing only in the high word differ too.
        let c = noisy(&image, 64, 1e4, 3.0, 42 | 1 << 40);
        assert!(a.iter().zip(&c).filter(|(x, y)| x != y).count() > 3000);
    }

    /// The counts of seed 1 at λ = 100 (PTRS) and λ = 3 (inversion), pinned: a change of
    /// generator, counter layout or sampler shows here first.
    #[test]
    fn seed_one_draws_these_counts() {
        let counts = |lambda: f64| -> Vec<f32> {
            noisy(&[1.0; 8], 8, lambda, 0.0, 1)
                .iter()
                .map(|v| (v * lambda as f32).round())
                .collect()
        };
        assert_eq!(
            counts(100.0),
            vec![114.0, 105.0, 92.0, 108.0, 92.0, 89.0, 98.0, 99.0]
        );
        assert_eq!(counts(3.0), vec![5.0, 4.0, 2.0, 4.0, 2.0, 1.0, 3.0, 3.0]);
    }

    /// Per pixel over 4000 seeds: the mean and variance of the counts are Poisson's (λ, λ), to
    /// 5 standard errors (the sample variance's is sqrt((λ + 2λ²)/K) for Poisson); with
    /// electronic noise the variance is λ + σ². The chance of no photon at λ = 0.5 is e^-0.5,
    /// and λ = 9.9 and 10 sit on either side of the switch from inversion to PTRS.
    #[test]
    fn counts_are_poisson_per_pixel() {
        let n0 = 1000.0;
        let lambdas = [0.5, 3.0, 9.9, 10.0, 20.0, 1000.0, 1e5];
        let image: Vec<f32> = lambdas.iter().map(|l| (l / n0) as f32).collect();
        let k = 4000;
        for sigma in [0.0, 10.0] {
            let mut sum = vec![0.0f64; lambdas.len()];
            let mut sum2 = vec![0.0f64; lambdas.len()];
            let mut zeros = 0usize;
            for seed in 0..k {
                let v = noisy(&image, lambdas.len(), n0, sigma, seed);
                for (i, x) in v.iter().enumerate() {
                    let c = *x as f64 * n0;
                    sum[i] += c;
                    sum2[i] += c * c;
                }
                zeros += (v[0] == 0.0) as usize;
            }
            let kf = k as f64;
            for i in 0..lambdas.len() {
                // The image holds λ / N0 in f32.
                let l = image[i] as f64 * n0;
                let mean = sum[i] / kf;
                let var = (sum2[i] - kf * mean * mean) / (kf - 1.0);
                let want_var = l + sigma * sigma;
                let se_mean = (want_var / kf).sqrt();
                let se_var = ((want_var + 2.0 * want_var * want_var) / kf).sqrt();
                assert!(
                    (mean - l).abs() < 5.0 * se_mean,
                    "σ {sigma} λ {l}: mean {mean}"
                );
                assert!(
                    (var - want_var).abs() < 5.0 * se_var,
                    "σ {sigma} λ {l}: var {var}"
                );
            }
            if sigma == 0.0 {
                let p0 = zeros as f64 / kf;
                let want = (-0.5f64).exp();
                let se = (want * (1.0 - want) / kf).sqrt();
                assert!((p0 - want).abs() < 5.0 * se, "P(0) = {p0}");
            }
        }
    }

    /// The whole distribution, not only two moments: at λ = 4 (inversion) and λ = 30 (PTRS),
    /// 20000 draws of one pixel over seeds against Poisson's probabilities by a χ² test over
    /// the counts with expected frequency >= 5 (the rest pooled in the tails); the bound is
    /// the 0.999 quantile of χ² for those degrees of freedom (Wilson-Hilferty).
    #[test]
    fn counts_follow_the_poisson_distribution() {
        for lambda in [4.0f64, 30.0] {
            let draws = 20000u64;
            let mut hist = vec![0usize; 200];
            for seed in 0..draws {
                let v = noisy(&[1.0], 1, lambda, 0.0, seed)[0] as f64 * lambda;
                hist[(v.round() as usize).min(199)] += 1;
            }
            let mut pmf = vec![0f64; 200];
            let mut p = (-lambda).exp();
            for (k, slot) in pmf.iter_mut().enumerate() {
                *slot = p;
                p *= lambda / (k as f64 + 1.0);
            }
            let n = draws as f64;
            // Bins from lo to hi hold at least 5 expected draws; the tails are pooled.
            let lo = (0..200).find(|&k| pmf[k] * n >= 5.0).unwrap();
            let hi = (0..200).rev().find(|&k| pmf[k] * n >= 5.0).unwrap();
            let mut chi2 = 0.0;
            let mut cells = 0;
            let mut add = |observed: f64, expected: f64| {
                chi2 += (observed - expected).powi(2) / expected;
                cells += 1;
            };
            let below: (f64, f64) =
                (0..lo).fold((0.0, 0.0), |a, k| (a.0 + hist[k] as f64, a.1 + pmf[k] * n));
            let above_p: f64 = 1.0 - pmf[..=hi].iter().sum::<f64>();
            let above: f64 = hist[hi + 1..].iter().sum::<usize>() as f64;
            if below.1 > 0.0 {
                add(below.0, below.1);
            }
            for k in lo..=hi {
                add(hist[k] as f64, pmf[k] * n);
            }
            add(above, above_p * n);
            let dof = (cells - 1) as f64;
            let z = 3.09; // the 0.999 normal quantile
            let q = dof * (1.0 - 2.0 / (9.0 * dof) + z * (2.0 / (9.0 * dof)).sqrt()).powi(3);
            assert!(
                chi2 < q,
                "λ {lambda}: χ² {chi2:.1} over {dof} dof, bound {q:.1}"
            );
        }
    }

    #[test]
    fn bad_noise_is_refused() {
        let n = |p, s| Noise {
            photons_per_pixel: p,
            electronic_sigma_photons: s,
            seed: 0,
        };
        let mut img = [0.5f32; 6];
        assert_eq!(
            n(0.0, 0.0).apply(&mut img, 3).unwrap_err().to_string(),
            "`photons_per_pixel`: 0 must be positive"
        );
        assert_eq!(
            n(f64::NAN, 0.0).apply(&mut img, 3).unwrap_err().to_string(),
            "`photons_per_pixel`: NaN must be positive"
        );
        assert_eq!(
            n(1.0, -1.0).apply(&mut img, 3).unwrap_err().to_string(),
            "`electronic_sigma_photons`: -1 must be >= 0"
        );
        assert_eq!(
            n(1e16, 0.0).apply(&mut img, 3).unwrap_err().to_string(),
            "`photons_per_pixel`: 10000000000000000 is beyond 1e15"
        );
        // The largest count and a bright pixel (scatter may exceed the open field) still draw.
        let mut bright = [1e9f32, 0.5];
        n(1e15, 0.0).apply(&mut bright, 2).unwrap();
        assert!((bright[0] / 1e3 - 1.0).abs() < 1e-6, "{}", bright[0]);
        assert_eq!(
            n(1.0, 0.0).apply(&mut img, 4).unwrap_err().to_string(),
            "`cols`: 4 does not divide the image's 6 pixels"
        );
        // Dark pixels read 0 without electronic noise.
        let mut dark = [0.0f32, -1.0];
        n(100.0, 0.0).apply(&mut dark, 2).unwrap();
        assert_eq!(dark, [0.0, 0.0]);
    }
}
