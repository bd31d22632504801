//! Quantum and electronic noise on an intensity image (I/I0, 1 in the open field).
//!
//! A pixel that would count N0 photons in the open field counts k ~ Poisson(N0 I/I0) behind the
//! object, plus Gaussian electronic noise of σ_e (in photons), and reads k / N0. Reproducible:
//! row r draws from ChaCha8 seeded with `seed`, stream r (rand_chacha), so the image depends on
//! the seed alone, not on threads or tiles; the Poisson and normal samplers are rand_distr's,
//! whose floating-point steps use the platform's `ln`/`exp`, so a platform whose libm rounds
//! differently could, rarely, move a count by one.
//!
//! Limits: the energy-integrating signal of a polychromatic beam is a compound Poisson sum
//! whose variance exceeds the photon count's (Swank factor); this draws photon counts only.
//! Pixels are independent (no detector blur correlating the noise).

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_distr::{Distribution, Normal, Poisson};

use super::error::PhysicsError;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Noise {
    /// Expected photons per pixel in the open field, N0.
    pub photons_per_pixel: f64,
    /// Electronic noise, standard deviation in photons; 0 for none.
    pub electronic_sigma_photons: f64,
    pub seed: u64,
}

impl Noise {
    pub fn check(&self) -> Result<(), PhysicsError> {
        if !(self.photons_per_pixel.is_finite() && self.photons_per_pixel > 0.0) {
            return Err(PhysicsError::field(
                "photons_per_pixel",
                format!("{} must be positive", self.photons_per_pixel),
            ));
        }
        // rand_distr's Poisson takes λ below 2^64; intensities are clamped at 1e3 below.
        if self.photons_per_pixel > 1e15 {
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
        let n0 = self.photons_per_pixel;
        let electronic =
            Normal::new(0.0, self.electronic_sigma_photons).expect("sigma checked finite and >= 0");
        for (r, row) in intensity.chunks_mut(cols).enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
            rng.set_stream(r as u64);
            for v in row {
                let lambda = n0 * (*v as f64).clamp(0.0, 1e3);
                let mut k = if lambda > 0.0 {
                    let poisson = Poisson::new(lambda).map_err(|e| {
                        PhysicsError::field("photons_per_pixel", format!("λ = {lambda}: {e}"))
                    })?;
                    poisson.sample(&mut rng)
                } else {
                    0.0
                };
                if self.electronic_sigma_photons > 0.0 {
                    k += electronic.sample(&mut rng);
                }
                *v = (k / n0) as f32;
            }
        }
        Ok(())
    }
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

    #[test]
    fn same_seed_same_image() {
        let image: Vec<f32> = (0..64 * 48).map(|i| (i % 97) as f32 / 97.0).collect();
        let a = noisy(&image, 64, 1e4, 3.0, 42);
        assert_eq!(a, noisy(&image, 64, 1e4, 3.0, 42));
        let b = noisy(&image, 64, 1e4, 3.0, 43);
        assert!(a.iter().zip(&b).filter(|(x, y)| x != y).count() > 3000);
        // Rows draw from their own streams: a row's noise does not depend on the rows above.
        let tail = noisy(&image[64 * 10..], 64, 1e4, 3.0, 42);
        assert_ne!(tail[..64], a[64 * 10..64 * 11]);
    }

    /// The counts of seed 1 at λ = 100, pinned: a change of generator, stream layout or sampler
    /// shows here first (and a platform that draws differently fails here).
    #[test]
    fn seed_one_draws_these_counts() {
        let counts: Vec<f32> = noisy(&[1.0; 8], 8, 100.0, 0.0, 1)
            .iter()
            .map(|v| (v * 100.0).round())
            .collect();
        assert_eq!(
            counts,
            vec![97.0, 103.0, 88.0, 107.0, 98.0, 89.0, 112.0, 99.0]
        );
    }

    /// Per pixel over 4000 seeds: the mean and variance of the counts are Poisson's (λ, λ), to
    /// 5 standard errors (the sample variance's is sqrt((λ + 2λ²)/K) for Poisson); with
    /// electronic noise the variance is λ + σ². The chance of no photon at λ = 0.5 is e^-0.5.
    #[test]
    fn counts_are_poisson_per_pixel() {
        let n0 = 1000.0;
        let lambdas = [0.5, 3.0, 20.0, 1000.0, 1e5];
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
            for (i, &l) in lambdas.iter().enumerate() {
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
