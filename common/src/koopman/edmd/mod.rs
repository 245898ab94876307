//! EDMD with control (Korda & Mezic 2018) from additive sufficient statistics, and the paper's
//! input-lifted form.
//!
//! With the regressor `w_k = [Psi(x_k); u_k / s_u; 1?]` (dimension `p = M + m (+1)`) and target
//! `z_{k+1} = Psi(x_{k+1})`, the accumulator keeps the paper's sums (eqs. koopman)
//! `G = sum w w^T` (p x p), `H = sum w z'^T` (p x M, the paper's `A_EDMD`), the output statistic
//! `S = sum z y^T` (M x ny) and the count `N`. All are plain sums, so accumulators of different cells merge by
//! addition. The fit solves `[A B d] = H^T G^+` (normal equations of least squares) with a truncated SVD
//! pseudo-inverse and optional Tikhonov term, and `C = S^T G_zz^+`.
//!
//! Departure from the paper: the sums are kept unnormalised (additivity) and divided by `N` only at fit
//! time, so that `tikhonov` is in the units of `G / N` and does not depend on how much data was merged.
//!
//! Layout: [`EdmdAccumulator`] (accumulator.rs: the sums, merging, the fits), [`KoopmanModel`] (model.rs:
//! the fitted model, prediction and rollout), [`InputLiftedModel`] (input_lifted.rs: the paper's form).

use super::observables::LiftingSpec;
use super::{check_rows, KoopmanError};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use serde::{Deserialize, Serialize};

mod accumulator;
mod input_lifted;
mod model;

pub use accumulator::EdmdAccumulator;
pub use input_lifted::InputLiftedModel;
pub use model::KoopmanModel;

/// What the output map `y = C z` reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum OutputKind {
    /// `y_k` is the current state `x_k` (the first `state_dim` coordinates of the lifting input).
    State,
    /// `y_k` is a measured output of `dim` coordinates supplied with each sample.
    Measured { dim: usize },
}

/// What an accumulator identifies; two accumulators merge only if their configs are equal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EdmdConfig {
    pub lifting: LiftingSpec,
    pub input_dim: usize,
    /// Adds a constant regressor, giving `z' = A z + B u + d` (the explicit affine term that replaces a
    /// constant observable).
    pub affine: bool,
    /// Per-input scale `s_u` (regressors use `u / s_u`, folded back into `B` at fit time); `None` = 1.
    pub input_scale: Option<Vec<f64>>,
    pub output: OutputKind,
}

impl EdmdConfig {
    /// Raw-state outputs, no affine term, unit input scale.
    pub fn new(lifting: LiftingSpec, input_dim: usize) -> Self {
        Self { lifting, input_dim, affine: false, input_scale: None, output: OutputKind::State }
    }
}

/// Options of the fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitOptions {
    /// Singular values of `G / N` below `rel_tol * sigma_max` are treated as zero (the numerical rank).
    pub rel_tol: f64,
    /// Tikhonov term `lambda`: solves with `(G / N + lambda I)` on the retained spectrum (ridge regression).
    pub tikhonov: f64,
    /// Without regularisation, a condition number of `G / N` above this is an error.
    pub max_condition: f64,
    /// Without regularisation, accept a rank-deficient `G` and use the truncated pseudo-inverse (the paper's
    /// `G^+`) instead of failing.
    pub allow_rank_deficient: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        // cond(G) is cond(data)^2: 1e12 still leaves ~4 significant digits in double precision.
        Self { rel_tol: 1e-12, tikhonov: 0.0, max_condition: 1e12, allow_rank_deficient: false }
    }
}

impl FitOptions {
    fn validate(&self) -> Result<(), KoopmanError> {
        if !(self.rel_tol.is_finite() && self.rel_tol > 0.0 && self.rel_tol < 1.0) {
            return Err(KoopmanError::InvalidParameter {
                name: "rel_tol",
                reason: format!("{} is not in (0, 1)", self.rel_tol),
            });
        }
        if !(self.tikhonov.is_finite() && self.tikhonov >= 0.0) {
            return Err(KoopmanError::InvalidParameter {
                name: "tikhonov",
                reason: format!("{} is not a non-negative finite number", self.tikhonov),
            });
        }
        if self.max_condition.is_nan() || self.max_condition <= 1.0 {
            return Err(KoopmanError::InvalidParameter {
                name: "max_condition",
                reason: format!("{} is not above 1", self.max_condition),
            });
        }
        Ok(())
    }
}

/// What the fit saw: the spectrum of `G / N` and the rank it used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Regression dimension `p`.
    pub dim: usize,
    /// Singular values above `rel_tol * sigma_max`.
    pub rank: usize,
    /// Singular values of `G / N`, nonincreasing.
    pub singular_values: Vec<f64>,
    /// `sigma_max / sigma_min` of `G / N`; `None` when `sigma_min` is exactly zero.
    pub condition: Option<f64>,
    pub samples: u64,
    pub rel_tol: f64,
    pub tikhonov: f64,
}

/// The spectrum of a symmetric PSD matrix and `X = (M + lambda I)^+ R` on its retained part.
pub(crate) fn regularised_solve(
    m: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    rel_tol: f64,
    tikhonov: f64,
) -> Result<(Mat<f64>, Vec<f64>, usize), KoopmanError> {
    let svd = m.thin_svd().map_err(|_| KoopmanError::SvdFailed { what: "Gram matrix" })?;
    let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
    let smax = s.first().copied().unwrap_or(0.0);
    let tol = rel_tol * smax;
    let rank = s.iter().filter(|v| **v > tol).count();
    // X = V diag(1 / (s + lambda)) U^T R over the retained singular triplets.
    let (u, v) = (svd.U().subcols(0, rank), svd.V().subcols(0, rank));
    let mut utr = Mat::<f64>::zeros(rank, rhs.ncols());
    matmul(utr.as_mut(), Accum::Replace, u.transpose(), rhs, 1.0, Par::Seq);
    for i in 0..rank {
        let d = 1.0 / (s[i] + tikhonov);
        for j in 0..rhs.ncols() {
            utr[(i, j)] *= d;
        }
    }
    let mut x = Mat::<f64>::zeros(m.ncols(), rhs.ncols());
    matmul(x.as_mut(), Accum::Replace, v, utr.as_ref(), 1.0, Par::Seq);
    Ok((x, s, rank))
}

pub(super) fn check_rollout(
    us: &[f64],
    m: usize,
    out: &[f64],
    ny: usize,
    steps: usize,
) -> Result<(), KoopmanError> {
    check_rows("rollout inputs", us, m, steps)?;
    check_rows("rollout outputs", out, ny, steps)
}
