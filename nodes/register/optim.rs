//! What the optimizers share: the batch objective they call, how they stop, what they return.
//!
//! An objective takes a batch of points and returns one value per point (lower is better): a
//! CMA-ES population, a simplex's vertices or a shrink step are one batch, so a renderer can
//! march all the poses in one frame (`DeviceScorer`) or keep several frames in flight.

use serde::Serialize;

/// Evaluates a batch of points; errors stop the optimizer and are returned as they are.
pub type Objective<'a, E> = dyn FnMut(&[Vec<f64>]) -> Result<Vec<f64>, E> + 'a;

/// Why an optimizer stopped. Only the tolerance stops are convergence; a budget or a broken
/// search is reported as such, never as a success.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Stop {
    /// The steps shrank below `tol_x` (converged).
    ToleranceX,
    /// The values of the population or simplex agree within `tol_f` (converged).
    ToleranceF,
    /// The evaluation budget ran out first (not converged).
    MaxEvaluations,
    /// CMA-ES: the covariance became ill-conditioned (condition number over 1e14), so its
    /// steps no longer mean anything (not converged).
    Conditioning,
    /// Every value in a batch was NaN or infinite: nothing to compare (not converged).
    NoFiniteValue,
}

impl Stop {
    pub fn converged(self) -> bool {
        matches!(self, Stop::ToleranceX | Stop::ToleranceF)
    }
}

impl std::fmt::Display for Stop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Stop::ToleranceX => "converged: steps below tol_x",
            Stop::ToleranceF => "converged: values agree within tol_f",
            Stop::MaxEvaluations => "not converged: the evaluation budget ran out",
            Stop::Conditioning => "not converged: the search covariance became ill-conditioned",
            Stop::NoFiniteValue => "not converged: no candidate had a finite value",
        })
    }
}

/// The best point found and how the search went.
#[derive(Clone, Debug)]
pub struct Outcome {
    pub x: Vec<f64>,
    pub f: f64,
    /// Points evaluated (every point of every batch).
    pub evaluations: usize,
    /// Generations (CMA-ES) or simplex steps (Nelder-Mead).
    pub iterations: usize,
    /// The best value after each iteration.
    pub history: Vec<f64>,
    pub stop: Stop,
}

/// NaN (a failed evaluation nobody reported) ranks last.
pub(crate) fn rank_value(f: f64) -> f64 {
    if f.is_nan() { f64::INFINITY } else { f }
}

/// Analytic test functions (a minimum of 0 at a known point) for the optimizer tests.
#[cfg(test)]
pub(crate) mod testfns {
    pub fn rosenbrock(x: &[f64]) -> f64 {
        x.windows(2)
            .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
            .sum()
    }

    /// An ill-scaled, rotated quadratic with its minimum at `centre`: the difference turned by
    /// the Householder reflection I - 2 v v^T (v = (1, ..., 1) / sqrt(n)), axis k scaled by
    /// 10^(4 k / (n - 1)) (condition number 1e4).
    pub fn quadratic(x: &[f64], centre: &[f64]) -> f64 {
        let n = x.len();
        let d: Vec<f64> = x.iter().zip(centre).map(|(a, b)| a - b).collect();
        let mean = d.iter().sum::<f64>() / n as f64;
        (0..n)
            .map(|k| {
                let y = d[k] - 2.0 * mean;
                10f64.powf(4.0 * k as f64 / (n - 1).max(1) as f64) * y * y
            })
            .sum()
    }

    pub fn batch<'a>(
        f: impl Fn(&[f64]) -> f64 + 'a,
        calls: &'a std::cell::Cell<usize>,
    ) -> impl FnMut(&[Vec<f64>]) -> Result<Vec<f64>, std::convert::Infallible> + 'a {
        move |xs| {
            calls.set(calls.get() + 1);
            Ok(xs.iter().map(|x| f(x)).collect())
        }
    }
}
