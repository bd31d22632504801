//! CMA-ES (Hansen's (mu/mu_w, lambda) evolution strategy with rank-one and rank-mu covariance
//! updates and cumulative step-size adaptation, as in "The CMA Evolution Strategy: A Tutorial",
//! 2016, and its `purecma`), with each generation evaluated as one batch.
//!
//! Written here rather than taken from the `cmaes` crate: that crate evaluates a population
//! point by point (or through rayon), where registration needs the whole population handed to
//! one call that renders it as a batch of views; the algorithm is 150 lines on 6 parameters.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::optim::{Objective, Outcome, Stop, rank_value};

/// CMA-ES settings. Units are those of the optimizer's parameters (registration scales
/// degrees and millimetres to comparable units first, see `ParamScale`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CmaesOptions {
    /// Candidates per generation; 0: Hansen's default 4 + floor(3 ln n) (9 for 6 parameters).
    pub population: usize,
    /// Initial step size: about a quarter to a half of the expected distance to the optimum.
    pub sigma: f64,
    pub max_evaluations: usize,
    /// Converged when sigma times the largest axis of the search distribution (and of its
    /// evolution path) is below this.
    pub tol_x: f64,
    /// Converged when the best values of the last 10 + 30 n / lambda generations and the current
    /// generation's values all lie within this.
    pub tol_f: f64,
    /// Seed of the sampling: a run is reproducible.
    pub seed: u64,
}

impl Default for CmaesOptions {
    fn default() -> Self {
        CmaesOptions {
            population: 0,
            sigma: 1.0,
            max_evaluations: 2000,
            tol_x: 1e-6,
            tol_f: 1e-12,
            seed: 1,
        }
    }
}

type Mat = Vec<Vec<f64>>;

/// Eigen-decomposition of a symmetric matrix by cyclic Jacobi rotations: (values, vectors as
/// columns). Exact enough in a handful of sweeps for the 6x6 covariances here.
pub fn symmetric_eigen(a: &Mat) -> (Vec<f64>, Mat) {
    let n = a.len();
    let mut a = a.clone();
    let mut v: Mat = (0..n)
        .map(|i| (0..n).map(|j| (i == j) as u8 as f64).collect())
        .collect();
    for _ in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        let diag: f64 = (0..n).map(|i| a[i][i] * a[i][i]).sum();
        if off <= 1e-30 * diag || off == 0.0 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                if a[p][q] == 0.0 {
                    continue;
                }
                // The rotation that zeroes a[p][q] (Numerical Recipes' stable form).
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (akp, akq) = (row[p], row[q]);
                    row[p] = c * akp - s * akq;
                    row[q] = s * akp + c * akq;
                }
                let (rp, rq) = (a[p].clone(), a[q].clone());
                for (k, (apk, aqk)) in rp.iter().zip(&rq).enumerate() {
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| a[i][i]).collect(), v)
}

fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    use rand::Rng;
    rng.sample(rand_distr::StandardNormal)
}

/// Minimises `f` from `x0`; each generation is one call of `f` with the whole population.
pub fn minimize<E>(
    f: &mut Objective<'_, E>,
    x0: &[f64],
    opts: &CmaesOptions,
) -> Result<Outcome, E> {
    let n = x0.len();
    let nf = n as f64;
    let lambda = if opts.population >= 2 {
        opts.population
    } else {
        4 + (3.0 * nf.ln()).floor() as usize
    };
    let mu = lambda / 2;
    let raw: Vec<f64> = (0..mu)
        .map(|i| ((lambda as f64 + 1.0) / 2.0).ln() - ((i + 1) as f64).ln())
        .collect();
    let wsum: f64 = raw.iter().sum();
    let w: Vec<f64> = raw.iter().map(|v| v / wsum).collect();
    let mueff = 1.0 / w.iter().map(|v| v * v).sum::<f64>();
    let cc = (4.0 + mueff / nf) / (nf + 4.0 + 2.0 * mueff / nf);
    let cs = (mueff + 2.0) / (nf + mueff + 5.0);
    let c1 = 2.0 / ((nf + 1.3).powi(2) + mueff);
    let cmu = (1.0 - c1).min(2.0 * (mueff - 2.0 + 1.0 / mueff) / ((nf + 2.0).powi(2) + mueff));
    let damps = 1.0 + 2.0 * (0f64).max(((mueff - 1.0) / (nf + 1.0)).sqrt() - 1.0) + cs;
    let chi_n = nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf));

    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut mean = x0.to_vec();
    let mut sigma = opts.sigma;
    let mut c: Mat = (0..n)
        .map(|i| (0..n).map(|j| (i == j) as u8 as f64).collect())
        .collect();
    let (mut b, mut d) = (c.clone(), vec![1.0; n]);
    let (mut pc, mut ps) = (vec![0.0; n], vec![0.0; n]);
    let (mut best_x, mut best_f) = (x0.to_vec(), f64::INFINITY);
    let mut history = Vec::new();
    let mut recent_best: Vec<f64> = Vec::new();
    let window = 10 + (30.0 * nf / lambda as f64).ceil() as usize;
    let (mut evaluations, mut generation) = (0usize, 0usize);

    let stop = loop {
        if evaluations + lambda > opts.max_evaluations {
            break Stop::MaxEvaluations;
        }
        // Sample: x = m + sigma B D z.
        let zs: Vec<Vec<f64>> = (0..lambda)
            .map(|_| (0..n).map(|_| standard_normal(&mut rng)).collect())
            .collect();
        let ys: Vec<Vec<f64>> = zs
            .iter()
            .map(|z| {
                (0..n)
                    .map(|i| (0..n).map(|k| b[i][k] * d[k] * z[k]).sum())
                    .collect()
            })
            .collect();
        let xs: Vec<Vec<f64>> = ys
            .iter()
            .map(|y| (0..n).map(|i| mean[i] + sigma * y[i]).collect())
            .collect();
        let values = f(&xs)?;
        evaluations += lambda;
        generation += 1;
        let values: Vec<f64> = values.into_iter().map(rank_value).collect();
        if values.iter().all(|v| !v.is_finite()) {
            break Stop::NoFiniteValue;
        }
        let mut order: Vec<usize> = (0..lambda).collect();
        order.sort_by(|&i, &j| values[i].total_cmp(&values[j]));
        if values[order[0]] < best_f {
            best_f = values[order[0]];
            best_x = xs[order[0]].clone();
        }
        history.push(best_f);
        recent_best.push(values[order[0]]);

        // Recombination: the new mean from the mu best, weighted.
        let yw: Vec<f64> = (0..n)
            .map(|i| (0..mu).map(|k| w[k] * ys[order[k]][i]).sum())
            .collect();
        for i in 0..n {
            mean[i] += sigma * yw[i];
        }
        // C^(-1/2) y_w = B D^-1 B^T y_w.
        let bty: Vec<f64> = (0..n)
            .map(|k| (0..n).map(|i| b[i][k] * yw[i]).sum::<f64>() / d[k])
            .collect();
        let cinv_y: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|k| b[i][k] * bty[k]).sum())
            .collect();
        let ks = (cs * (2.0 - cs) * mueff).sqrt();
        for i in 0..n {
            ps[i] = (1.0 - cs) * ps[i] + ks * cinv_y[i];
        }
        let ps_norm = ps.iter().map(|v| v * v).sum::<f64>().sqrt();
        let hsig = ps_norm / (1.0 - (1.0 - cs).powi(2 * generation as i32)).sqrt() / chi_n
            < 1.4 + 2.0 / (nf + 1.0);
        let kc = (cc * (2.0 - cc) * mueff).sqrt();
        for i in 0..n {
            pc[i] = (1.0 - cc) * pc[i] + if hsig { kc * yw[i] } else { 0.0 };
        }
        let dh = if hsig { 0.0 } else { c1 * cc * (2.0 - cc) };
        for i in 0..n {
            for j in 0..n {
                let rank_mu: f64 = (0..mu)
                    .map(|k| w[k] * ys[order[k]][i] * ys[order[k]][j])
                    .sum();
                c[i][j] = (1.0 - c1 - cmu + dh) * c[i][j] + c1 * pc[i] * pc[j] + cmu * rank_mu;
            }
        }
        sigma *= ((cs / damps) * (ps_norm / chi_n - 1.0)).exp();
        // Re-decompose (cheap at n = 6), keeping C exactly symmetric.
        let transposed = c.clone();
        for (i, row) in c.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = 0.5 * (*v + transposed[j][i]);
            }
        }
        let (values_c, vectors) = symmetric_eigen(&c);
        b = vectors;
        d = values_c.iter().map(|v| v.max(1e-300).sqrt()).collect();

        // Stops.
        let dmax = d.iter().copied().fold(0.0, f64::max);
        let dmin = d.iter().copied().fold(f64::INFINITY, f64::min);
        if (dmax / dmin).powi(2) > 1e14 {
            break Stop::Conditioning;
        }
        let axis = (0..n).map(|i| c[i][i].sqrt()).fold(0.0, f64::max);
        let path = pc.iter().map(|v| v.abs()).fold(0.0, f64::max);
        if sigma * axis < opts.tol_x && sigma * path < opts.tol_x {
            break Stop::ToleranceX;
        }
        if recent_best.len() >= window {
            let tail = &recent_best[recent_best.len() - window..];
            let finite = values.iter().copied().filter(|v| v.is_finite());
            let (lo, hi) = tail
                .iter()
                .copied()
                .chain(finite)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                    (l.min(v), h.max(v))
                });
            if hi - lo < opts.tol_f {
                break Stop::ToleranceF;
            }
        }
    };
    // The mean is the estimate CMA-ES converges to; it was not evaluated, so the best
    // evaluated point is returned (at convergence the two agree within tol_x).
    Ok(Outcome {
        x: best_x,
        f: best_f,
        evaluations,
        iterations: generation,
        history,
        stop,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::optim::testfns::{batch, quadratic, rosenbrock};
    use std::cell::Cell;

    #[test]
    fn eigen_decomposition_reconstructs_the_matrix() {
        let a = vec![
            vec![4.0, 1.0, 0.5],
            vec![1.0, 3.0, -0.2],
            vec![0.5, -0.2, 1.0],
        ];
        let (vals, v) = symmetric_eigen(&a);
        for i in 0..3 {
            for j in 0..3 {
                let r: f64 = (0..3).map(|k| v[i][k] * vals[k] * v[j][k]).sum();
                assert!((r - a[i][j]).abs() < 1e-12, "{i},{j}: {r}");
                let orth: f64 = (0..3).map(|k| v[k][i] * v[k][j]).sum();
                assert!((orth - (i == j) as u8 as f64).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn minimizes_rosenbrock_and_an_ill_conditioned_quadratic() {
        let calls = Cell::new(0);
        let opts = CmaesOptions {
            sigma: 0.5,
            max_evaluations: 20_000,
            tol_x: 1e-9,
            ..CmaesOptions::default()
        };
        let mut f = batch(rosenbrock, &calls);
        let out = minimize(&mut f, &[-1.0, 1.5, 0.5, -0.5], &opts).unwrap();
        assert!(out.stop.converged(), "{}", out.stop);
        assert!(out.x.iter().all(|v| (v - 1.0).abs() < 1e-5), "{:?}", out.x);
        assert!(out.f < 1e-10, "{}", out.f);
        // One batch per generation, of the default population (4 + 3 ln 4 = 8).
        assert_eq!(calls.get(), out.iterations);
        assert_eq!(out.evaluations, 8 * out.iterations);
        assert!(out.history.windows(2).all(|w| w[1] <= w[0]));

        let centre = [0.3, -2.0, 1.0, 4.0, 0.0, -1.0];
        let q = move |x: &[f64]| quadratic(x, &centre);
        let mut f = batch(q, &calls);
        let out = minimize(&mut f, &[0.0; 6], &CmaesOptions { sigma: 2.0, ..opts }).unwrap();
        assert!(out.stop.converged(), "{}", out.stop);
        for (x, c) in out.x.iter().zip(centre) {
            assert!((x - c).abs() < 1e-6, "{:?}", out.x);
        }
    }

    #[test]
    fn a_budget_stop_is_not_convergence_and_runs_are_reproducible() {
        let calls = Cell::new(0);
        let opts = CmaesOptions {
            max_evaluations: 50,
            ..CmaesOptions::default()
        };
        let run = || {
            let mut f = batch(rosenbrock, &calls);
            minimize(&mut f, &[-1.0, 1.5], &opts).unwrap()
        };
        let (a, b) = (run(), run());
        assert_eq!(a.stop, Stop::MaxEvaluations);
        assert!(!a.stop.converged());
        assert!(a.evaluations <= 50);
        assert_eq!(a.x, b.x);
        // Errors of the objective stop the search and come back unchanged.
        let mut failing =
            |_: &[Vec<f64>]| -> Result<Vec<f64>, String> { Err("device lost".into()) };
        let e = minimize(&mut failing, &[0.0], &opts).unwrap_err();
        assert_eq!(e, "device lost");
        // All-NaN values stop it too.
        let mut nan =
            |xs: &[Vec<f64>]| -> Result<Vec<f64>, String> { Ok(vec![f64::NAN; xs.len()]) };
        assert_eq!(
            minimize(&mut nan, &[0.0, 0.0], &opts).unwrap().stop,
            Stop::NoFiniteValue
        );
    }
}
