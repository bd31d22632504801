//! Nelder-Mead with the dimension-adaptive coefficients of Gao and Han (2012), the local stage.
//! The starting simplex and every shrink are one batch each; a reflection, expansion or
//! contraction is one point (the method is sequential there).
//!
//! Written here rather than taken from `argmin`: its Nelder-Mead asks for one point at a time,
//! which would render the n + 1 starting vertices and each shrink's n points one frame each.

use serde::{Deserialize, Serialize};

use super::optim::{Objective, Outcome, Stop, rank_value};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NelderMeadOptions {
    /// Edge of the starting simplex along each axis (in the parameters' units).
    pub step: f64,
    pub max_evaluations: usize,
    /// Converged when every vertex is within `tol_x` of the best (max norm) and every value
    /// within `tol_f` of the best, both at once (as SciPy's xatol and fatol).
    pub tol_x: f64,
    pub tol_f: f64,
}

impl Default for NelderMeadOptions {
    fn default() -> Self {
        NelderMeadOptions {
            step: 0.5,
            max_evaluations: 1000,
            tol_x: 1e-4,
            tol_f: 1e-8,
        }
    }
}

/// Counts the points it hands to the objective.
struct Counted<'f, 'a, E> {
    f: &'f mut Objective<'a, E>,
    evaluations: usize,
}

impl<E> Counted<'_, '_, E> {
    fn batch(&mut self, xs: Vec<Vec<f64>>) -> Result<Vec<(Vec<f64>, f64)>, E> {
        let v = (self.f)(&xs)?;
        self.evaluations += xs.len();
        Ok(xs.into_iter().zip(v.into_iter().map(rank_value)).collect())
    }

    fn one(&mut self, x: Vec<f64>) -> Result<(Vec<f64>, f64), E> {
        Ok(self.batch(vec![x])?.remove(0))
    }
}

/// Minimises `f` from `x0`.
pub fn minimize<E>(
    f: &mut Objective<'_, E>,
    x0: &[f64],
    opts: &NelderMeadOptions,
) -> Result<Outcome, E> {
    let n = x0.len();
    let nf = n as f64;
    let (alpha, beta, gamma, delta) = if n > 1 {
        (1.0, 1.0 + 2.0 / nf, 0.75 - 1.0 / (2.0 * nf), 1.0 - 1.0 / nf)
    } else {
        (1.0, 2.0, 0.5, 0.5)
    };
    let mut f = Counted { f, evaluations: 0 };
    let mut start = vec![x0.to_vec()];
    for i in 0..n {
        let mut x = x0.to_vec();
        x[i] += opts.step;
        start.push(x);
    }
    let mut simplex = f.batch(start)?;
    let mut history = Vec::new();
    let mut iterations = 0usize;
    let stop = loop {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        history.push(simplex[0].1);
        if !simplex[0].1.is_finite() {
            break Stop::NoFiniteValue;
        }
        let (best, fbest) = (&simplex[0].0, simplex[0].1);
        let spread_x = simplex[1..]
            .iter()
            .flat_map(|(x, _)| x.iter().zip(best).map(|(a, b)| (a - b).abs()))
            .fold(0.0, f64::max);
        let spread_f = simplex[1..]
            .iter()
            .map(|(_, v)| (v - fbest).abs())
            .fold(0.0, f64::max);
        if spread_x <= opts.tol_x && spread_f <= opts.tol_f {
            break Stop::ToleranceX;
        }
        // A step takes at most a reflection, a contraction and a shrink of n points.
        if f.evaluations + n + 2 > opts.max_evaluations {
            break Stop::MaxEvaluations;
        }
        iterations += 1;
        let centroid: Vec<f64> = (0..n)
            .map(|i| simplex[..n].iter().map(|(x, _)| x[i]).sum::<f64>() / nf)
            .collect();
        let worst = simplex[n].clone();
        // The point at `t` along the line from the centroid through the worst vertex.
        let along = |t: f64| -> Vec<f64> {
            (0..n)
                .map(|i| centroid[i] + t * (worst.0[i] - centroid[i]))
                .collect()
        };
        let reflected = f.one(along(-alpha))?;
        if reflected.1 < simplex[0].1 {
            let expanded = f.one(along(-alpha * beta))?;
            simplex[n] = if expanded.1 < reflected.1 {
                expanded
            } else {
                reflected
            };
            continue;
        }
        if reflected.1 < simplex[n - 1].1 {
            simplex[n] = reflected;
            continue;
        }
        // Contract outside (towards the reflection) or inside (towards the worst vertex).
        let outside = reflected.1 < worst.1;
        let contracted = f.one(along(if outside { -alpha * gamma } else { gamma }))?;
        if contracted.1 <= if outside { reflected.1 } else { worst.1 } {
            simplex[n] = contracted;
            continue;
        }
        // Shrink every vertex towards the best: one batch.
        let b = simplex[0].0.clone();
        let shrunk: Vec<Vec<f64>> = simplex[1..]
            .iter()
            .map(|(x, _)| (0..n).map(|i| b[i] + delta * (x[i] - b[i])).collect())
            .collect();
        let fresh = f.batch(shrunk)?;
        simplex.truncate(1);
        simplex.extend(fresh);
    };
    let (x, fx) = simplex.swap_remove(0);
    Ok(Outcome {
        x,
        f: fx,
        evaluations: f.evaluations,
        iterations,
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
    fn minimizes_rosenbrock_and_a_quadratic() {
        let calls = Cell::new(0);
        let opts = NelderMeadOptions {
            step: 0.5,
            max_evaluations: 5000,
            tol_x: 1e-8,
            tol_f: 1e-12,
        };
        let mut f = batch(rosenbrock, &calls);
        let out = minimize(&mut f, &[-1.2, 1.0], &opts).unwrap();
        assert!(out.stop.converged(), "{}", out.stop);
        assert!(out.x.iter().all(|v| (v - 1.0).abs() < 1e-6), "{:?}", out.x);
        assert!(out.history.windows(2).all(|w| w[1] <= w[0]));

        let centre = [0.3, -2.0, 1.0, 4.0, 0.0, -1.0];
        let q = move |x: &[f64]| quadratic(x, &centre);
        let mut f = batch(q, &calls);
        let out = minimize(&mut f, &[0.0; 6], &opts).unwrap();
        assert!(out.stop.converged(), "{}", out.stop);
        for (x, c) in out.x.iter().zip(centre) {
            assert!((x - c).abs() < 1e-5, "{:?}", out.x);
        }
    }

    #[test]
    fn the_starting_simplex_is_one_batch_and_a_budget_stop_is_not_convergence() {
        let sizes = std::cell::RefCell::new(Vec::new());
        let mut f = |xs: &[Vec<f64>]| -> Result<Vec<f64>, String> {
            sizes.borrow_mut().push(xs.len());
            Ok(xs.iter().map(|x| rosenbrock(x)).collect())
        };
        let out = minimize(
            &mut f,
            &[-1.2, 1.0, 0.0],
            &NelderMeadOptions {
                max_evaluations: 30,
                ..NelderMeadOptions::default()
            },
        )
        .unwrap();
        assert_eq!(sizes.borrow()[0], 4);
        assert_eq!(out.stop, Stop::MaxEvaluations);
        assert!(!out.stop.converged());
        assert!(out.evaluations <= 30, "{}", out.evaluations);
        assert_eq!(out.evaluations, sizes.borrow().iter().sum::<usize>());
    }
}
