//! EDMD with control (Korda & Mezic 2018) from additive sufficient statistics, and the paper's
//! input-lifted form.
//!
//! With the regressor `w_k = [Psi(x_k); u_k / s_u; 1?]` (dimension `p = M + m (+1)`) and target
//! `z_{k+1} = Psi(x_{k+1})`, the accumulator keeps the paper's sums (eqs. koopman)
//! `G = sum w w^T` (p x p), `H = sum w z'^T` (p x M, the paper's `A_EDMD`), the output statistic
//! `S = sum z y^T` (M x ny) and the count `N`. All are plain sums, so accumulators of different cells merge by
//! addition. The fit solves `[A B d] = H^T G^+` (normal equations of least squares) and `C = S^T G_zz^+`,
//! with an optional Tikhonov term: one Cholesky factorisation where `G` has full numerical rank, the
//! truncated pseudo-inverse from its symmetric eigendecomposition where it has not ([`regularised_solve`]).
//!
//! Speed: a push lifts straight into a preallocated sample-per-row block (every observable a contiguous
//! column), adds `G` as a symmetric rank-b update of its lower triangle, reads `S` out of `G` when the
//! outputs are the lifted state's identity block, and splits pushes of >= 2048 samples in two halves on two
//! threads, whose sums are added in a fixed order.
//!
//! Departure from the paper: the sums are kept unnormalised (additivity) and divided by `N` only at fit
//! time, so that `tikhonov` is in the units of `G / N` and does not depend on how much data was merged.
//!
//! Layout: [`EdmdAccumulator`] (accumulator.rs: the sums, merging, the fits), [`KoopmanModel`] (model.rs:
//! the fitted model, prediction and rollout), [`InputLiftedModel`] (input_lifted.rs: the paper's form).

use super::observables::LiftingSpec;
use super::{check_rows, KoopmanError};
use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt;
use faer::linalg::evd::{self, ComputeEigenvectors};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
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

/// The spectrum of a symmetric PSD matrix `M` and `X = (M + lambda I)^+ R` on its retained part.
///
/// `M` is symmetric, so its singular values are its eigenvalues' magnitudes: the spectrum comes from the
/// symmetric eigensolver without eigenvectors (a tridiagonal reduction, a fraction of an SVD's work). When
/// every eigenvalue is retained the solve is one Cholesky factorisation of `M + lambda I` and two triangular
/// solves, which is exact there; a rank-deficient `M` (or a Cholesky that meets a non-positive pivot, as
/// rounding can at a condition near 1/eps) takes the eigenvectors and the truncated pseudo-inverse
/// `V diag(sign / (|l| + lambda)) V^T R` over the retained eigenpairs, the SVD's `V S^+ U^T R` written with
/// `U = V sign(l)`.
pub(crate) fn regularised_solve(
    m: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    rel_tol: f64,
    tikhonov: f64,
) -> Result<(Mat<f64>, Vec<f64>, usize), KoopmanError> {
    let n = m.nrows();
    let failed = |_| KoopmanError::SvdFailed { what: "Gram matrix" };
    let eig = |vectors: Option<MatMut<'_, f64>>, values: &mut Diag<f64>| {
        let compute = if vectors.is_some() { ComputeEigenvectors::Yes } else { ComputeEigenvectors::No };
        let scratch = evd::self_adjoint_evd_scratch::<f64>(n, compute, Par::Seq, Default::default());
        let mut buf = MemBuffer::new(scratch);
        evd::self_adjoint_evd(
            m,
            values.as_mut(),
            vectors,
            Par::Seq,
            MemStack::new(&mut buf),
            Default::default(),
        )
    };
    let mut values = Diag::<f64>::zeros(n);
    eig(None, &mut values).map_err(failed)?;
    let mut s: Vec<f64> = values.column_vector().iter().map(|l| l.abs()).collect();
    s.sort_by(|a, b| b.total_cmp(a));
    let tol = rel_tol * s.first().copied().unwrap_or(0.0);
    let rank = s.iter().filter(|v| **v > tol).count();
    if rank == n && n > 0 {
        let mut l = Mat::from_fn(n, n, |i, j| m[(i, j)] + if i == j { tikhonov } else { 0.0 });
        let scratch = llt::factor::cholesky_in_place_scratch::<f64>(n, Par::Seq, Default::default());
        let mut buf = MemBuffer::new(scratch);
        let factored = llt::factor::cholesky_in_place(
            l.as_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(&mut buf),
            Default::default(),
        );
        if factored.is_ok() {
            let mut x = rhs.to_owned();
            let mut none = MemBuffer::new(StackReq::EMPTY);
            llt::solve::solve_in_place(l.as_ref(), x.as_mut(), Par::Seq, MemStack::new(&mut none));
            return Ok((x, s, rank));
        }
    }
    let mut v = Mat::<f64>::zeros(n, n);
    eig(Some(v.as_mut()), &mut values).map_err(failed)?;
    // X = sum over retained eigenpairs of v sign(l) / (|l| + lambda) v^T R.
    let lambda: Vec<f64> = values.column_vector().iter().copied().collect();
    let keep: Vec<usize> = (0..n).filter(|&i| lambda[i].abs() > tol).collect();
    let vr = Mat::from_fn(n, keep.len(), |i, k| v[(i, keep[k])]);
    let mut vtr = Mat::<f64>::zeros(keep.len(), rhs.ncols());
    matmul(vtr.as_mut(), Accum::Replace, vr.transpose(), rhs, 1.0, Par::Seq);
    for (k, &i) in keep.iter().enumerate() {
        let l = lambda[i];
        let d = l.signum() / (l.abs() + tikhonov);
        for j in 0..rhs.ncols() {
            vtr[(k, j)] *= d;
        }
    }
    let mut x = Mat::<f64>::zeros(n, rhs.ncols());
    matmul(x.as_mut(), Accum::Replace, vr.as_ref(), vtr.as_ref(), 1.0, Par::Seq);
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The SVD form: `X = V diag(1 / (s + lambda)) U^T R` over the singular values above `rel_tol s_max`.
    fn svd_reference(
        m: MatRef<'_, f64>,
        rhs: MatRef<'_, f64>,
        rel_tol: f64,
        tikhonov: f64,
    ) -> (Mat<f64>, Vec<f64>, usize) {
        let svd = m.thin_svd().unwrap();
        let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
        let rank = s.iter().filter(|v| **v > rel_tol * s[0]).count();
        let d = Mat::from_fn(rank, rank, |i, j| if i == j { 1.0 / (s[i] + tikhonov) } else { 0.0 });
        let (u, v) = (svd.U().subcols(0, rank), svd.V().subcols(0, rank));
        (v * d * u.transpose() * rhs, s, rank)
    }

    #[test]
    fn cholesky_and_eigen_solves_match_the_svd_pseudo_inverse() {
        // Grams of random data of full rank (the Cholesky path) and of rank 7 in 12 (the truncated eigen
        // path), with and without a ridge. Both forms are backward stable on matrices of condition ~1e2-1e3,
        // so they agree to ~1e-13; 1e-10 relative would still catch a dropped or mis-scaled eigenpair (O(1)).
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut random = |r: usize, c: usize| Mat::<f64>::from_fn(r, c, |_, _| rng.random::<f64>() - 0.5);
        for rank in [12, 7] {
            let data = random(12, rank) * random(rank, 300);
            let g = &data * data.transpose() * faer::Scale(1.0 / 300.0);
            let rhs = random(12, 5);
            for tikhonov in [0.0, 1e-3] {
                let (x, s, r) = regularised_solve(g.as_ref(), rhs.as_ref(), 1e-10, tikhonov).unwrap();
                let (want, s_want, r_want) = svd_reference(g.as_ref(), rhs.as_ref(), 1e-10, tikhonov);
                assert_eq!(r, r_want, "rank {rank} ridge {tikhonov}");
                for (a, b) in s.iter().zip(&s_want) {
                    assert!((a - b).abs() <= 1e-13 * s_want[0], "spectrum {a} vs {b}");
                }
                let err = (&x - &want).norm_max() / want.norm_max();
                assert!(err <= 1e-10, "rank {rank} ridge {tikhonov}: relative difference {err:e}");
            }
        }
    }
}
