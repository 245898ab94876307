//! SINDy-style sparse regression (Brunton, Proctor & Kutz 2016): sequentially thresholded least squares
//! (STLSQ) over the same library and the same additive statistics as EDMD.
//!
//! Each lifted target `z'_i` is regressed on the regressors `w`; coefficients whose *contribution scale*
//! `|theta_ij| * rms(w_j)` falls below `threshold` are zeroed and the rest refitted, until the support stops
//! changing. Departure from plain STLSQ: thresholding the contribution (coefficient times the regressor's
//! RMS, `sqrt(G_jj / N)`) instead of the raw coefficient makes the threshold independent of each
//! observable's units. Working on `G` and `H` means the sparse fit also merges across cells.

use super::edmd::{regularised_solve, EdmdAccumulator, FitOptions, KoopmanModel};
use super::KoopmanError;
use faer::Mat;
use serde::{Deserialize, Serialize};

/// STLSQ options.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SindyOptions {
    /// Contribution threshold (units of the targets).
    pub threshold: f64,
    pub max_iter: usize,
    /// Solver options for each restricted least-squares problem (tikhonov = SINDy's ridge `alpha`).
    pub fit: FitOptions,
}

impl Default for SindyOptions {
    fn default() -> Self {
        Self {
            threshold: 1e-3,
            max_iter: 20,
            fit: FitOptions { allow_rank_deficient: true, ..FitOptions::default() },
        }
    }
}

/// What the sparse fit kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SindyReport {
    /// Nonzero coefficients per lifted target.
    pub support: Vec<usize>,
    pub nonzeros: usize,
    /// Iterations until the supports stopped changing (the maximum over targets).
    pub iterations: usize,
}

impl EdmdAccumulator {
    /// Sparse `[A B d]` by STLSQ on the accumulated statistics; `C` as in [`EdmdAccumulator::fit`].
    pub fn fit_sindy(&self, opts: &SindyOptions) -> Result<(KoopmanModel, SindyReport), KoopmanError> {
        if !(opts.threshold.is_finite() && opts.threshold >= 0.0) {
            return Err(KoopmanError::InvalidParameter {
                name: "threshold",
                reason: format!("{} is not a non-negative finite number", opts.threshold),
            });
        }
        // The dense fit gives the starting point (and all the input checks and the spectrum report).
        let (mut theta, report) = self.solve_theta(&opts.fit)?;
        let p = self.regression_dim();
        let big_m = theta.nrows();
        let inv = 1.0 / self.count() as f64;
        let g = self.gram();
        let h = self.cross();
        let rms: Vec<f64> = (0..p).map(|j| (g[(j, j)] * inv).max(0.0).sqrt()).collect();
        let mut support = vec![0usize; big_m];
        let mut iterations = 0;
        for i in 0..big_m {
            let mut active: Vec<usize> = (0..p).collect();
            let mut it = 0;
            loop {
                it += 1;
                let keep: Vec<usize> = active
                    .iter()
                    .copied()
                    .filter(|&j| theta[(i, j)].abs() * rms[j] >= opts.threshold)
                    .collect();
                let changed = keep.len() != active.len();
                active = keep;
                for j in 0..p {
                    if !active.contains(&j) {
                        theta[(i, j)] = 0.0;
                    }
                }
                if active.is_empty() || (!changed && it > 1) || it > opts.max_iter {
                    break;
                }
                // Restricted normal equations G[S,S] theta_S = H[S,i].
                let k = active.len();
                let gs = Mat::from_fn(k, k, |a, b| g[(active[a], active[b])] * inv);
                let hs = Mat::from_fn(k, 1, |a, _| h[(active[a], i)] * inv);
                let (x, _, _) =
                    regularised_solve(gs.as_ref(), hs.as_ref(), opts.fit.rel_tol, opts.fit.tikhonov)?;
                for (a, &j) in active.iter().enumerate() {
                    theta[(i, j)] = x[(a, 0)];
                }
                if !changed {
                    break;
                }
            }
            support[i] = active.len();
            iterations = iterations.max(it);
        }
        let c = self.solve_output(&opts.fit)?;
        let nonzeros = support.iter().sum();
        Ok((self.model_from_theta(theta.as_ref(), c, report), SindyReport { support, nonzeros, iterations }))
    }
}
