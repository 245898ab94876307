//! The paper's input-lifted form over the joint state-and-input vector.

use super::{check_rollout, EdmdAccumulator, EdmdConfig, FitOptions, FitReport};
use crate::koopman::metrics::Predictor;
use crate::koopman::observables::{Lifting, LiftingSpec};
use crate::koopman::{check_finite, check_rows, row_count, KoopmanError};
use crate::linalg::DMat;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use serde::{Deserialize, Serialize};

/// The paper's input-lifted form: `Psi(x_{k+1}, u_{k+1}) ~ K_d^T Psi(x_k, u_k)` with `K_d = G^+ A_EDMD`
/// (eq. koopman) over the joint vector `s = (x, u)`. Kept for the observables study; LQR uses
/// [`KoopmanModel`], which is linear in `u` by construction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "InputLiftedWire", into = "InputLiftedWire")]
pub struct InputLiftedModel {
    lifting: Lifting,
    state_dim: usize,
    control_dim: usize,
    /// `K_d^T` (M x M): `psi_{k+1} = K_d^T psi_k`.
    kt: Mat<f64>,
    report: FitReport,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct InputLiftedWire {
    lifting: LiftingSpec,
    state_dim: usize,
    /// `K_d` (M x M) in the paper's row convention `psi_{k+1}^T = psi_k^T K_d`.
    k_d: DMat,
    report: FitReport,
}

impl From<InputLiftedModel> for InputLiftedWire {
    fn from(m: InputLiftedModel) -> Self {
        Self {
            k_d: DMat::from_faer(m.kt.transpose()),
            lifting: m.lifting.into(),
            state_dim: m.state_dim,
            report: m.report,
        }
    }
}

impl TryFrom<InputLiftedWire> for InputLiftedModel {
    type Error = KoopmanError;
    fn try_from(w: InputLiftedWire) -> Result<Self, KoopmanError> {
        let lifting = Lifting::new(w.lifting)?;
        let k = w.k_d.to_faer().map_err(|source| KoopmanError::Matrix { what: "K_d", source })?;
        let md = lifting.dim();
        if k.nrows() != md || k.ncols() != md {
            return Err(KoopmanError::DimensionMismatch {
                what: "K_d",
                expected: md * md,
                got: k.nrows() * k.ncols(),
            });
        }
        if w.state_dim == 0 || w.state_dim >= lifting.state_dim() {
            return Err(KoopmanError::DimensionMismatch {
                what: "input-lifted state dim (below n + m)",
                expected: lifting.state_dim(),
                got: w.state_dim,
            });
        }
        Ok(Self {
            control_dim: lifting.state_dim() - w.state_dim,
            state_dim: w.state_dim,
            kt: k.transpose().to_owned(),
            lifting,
            report: w.report,
        })
    }
}

impl InputLiftedModel {
    /// Fits `K_d` on a trajectory: `x` has `T` rows of `n`, `u` has `T - 1` rows of `m`; the transitions are
    /// `s_k = (x_k, u_k) -> s_{k+1}` for `k = 0..T-2`. The lifting acts on `s` (state_dim `n + m`, identity
    /// first, no delays), e.g. [`LiftingSpec::paper_combined`].
    pub fn fit_trajectory(
        spec: LiftingSpec,
        n: usize,
        m: usize,
        x: &[f64],
        u: &[f64],
        opts: &FitOptions,
    ) -> Result<Self, KoopmanError> {
        let lifting = Lifting::new(spec.clone())?;
        if lifting.state_dim() != n + m || lifting.input_dim() != n + m {
            return Err(KoopmanError::DimensionMismatch {
                what: "input-lifted lifting input (n + m, no delays)",
                expected: n + m,
                got: lifting.input_dim(),
            });
        }
        if lifting.identity_offset() != Some(0) {
            return Err(KoopmanError::InvalidParameter {
                name: "lifting",
                reason: "the input-lifted form reads x back from an identity block that must come first"
                    .into(),
            });
        }
        let t_len = row_count("trajectory states", x, n)?;
        check_rows("trajectory inputs", u, m, t_len.saturating_sub(1))?;
        check_finite("trajectory states", x, n)?;
        check_finite("trajectory inputs", u, m.max(1))?;
        if t_len < 3 {
            return Err(KoopmanError::TooFewSamples { samples: t_len as u64, needed: 3 });
        }
        let mut s = Vec::with_capacity((t_len - 1) * (n + m));
        for k in 0..t_len - 1 {
            s.extend_from_slice(&x[k * n..(k + 1) * n]);
            s.extend_from_slice(&u[k * m..(k + 1) * m]);
        }
        let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec, 0))?;
        acc.push_trajectory(&s, &[], None)?;
        Self::from_accumulator(&acc, n, opts)
    }

    /// `K_d` from an accumulator with no inputs over `s = (x, u)` (so `H` is the paper's `A_EDMD`).
    pub fn from_accumulator(
        acc: &EdmdAccumulator,
        n: usize,
        opts: &FitOptions,
    ) -> Result<Self, KoopmanError> {
        let lifting = acc.lifting().clone();
        if acc.config().input_dim != 0 || acc.config().affine || n >= lifting.state_dim() {
            return Err(KoopmanError::InvalidParameter {
                name: "accumulator",
                reason:
                    "the input-lifted form needs an accumulator without inputs or affine term over s = (x, u)"
                        .into(),
            });
        }
        let (theta, report) = acc.solve_theta(opts)?;
        Ok(Self { state_dim: n, control_dim: lifting.state_dim() - n, kt: theta, lifting, report })
    }

    /// `K_d` in the paper's convention.
    pub fn k_d(&self) -> Mat<f64> {
        self.kt.transpose().to_owned()
    }
    pub fn report(&self) -> &FitReport {
        &self.report
    }
    pub fn lifting(&self) -> &Lifting {
        &self.lifting
    }

    /// Local linearisation at `(x0, u0)`: `A = [K_d^T dPsi/dx]_x`, `B = [K_d^T dPsi/du]_x` (the paper's
    /// eq. 8 reading; departure: the paper's block form also propagates `u`, which is an exogenous input
    /// here, so only the `x` rows are returned).
    pub fn linearise(&self, x0: &[f64], u0: &[f64]) -> Result<(Mat<f64>, Mat<f64>), KoopmanError> {
        let (n, m, md) = (self.state_dim, self.control_dim, self.lifting.dim());
        if x0.len() != n || u0.len() != m {
            return Err(KoopmanError::DimensionMismatch {
                what: "linearisation point (x0, u0)",
                expected: n + m,
                got: x0.len() + u0.len(),
            });
        }
        let s: Vec<f64> = x0.iter().chain(u0).copied().collect();
        let mut jac = vec![0.0; md * (n + m)];
        self.lifting.jacobian_into(&s, &mut jac)?;
        let j = Mat::from_fn(md, n + m, |r, c| jac[r * (n + m) + c]);
        let mut l = Mat::<f64>::zeros(n, n + m);
        matmul(l.as_mut(), Accum::Replace, self.kt.as_ref().subrows(0, n), j.as_ref(), 1.0, Par::Seq);
        Ok((l.as_ref().subcols(0, n).to_owned(), l.as_ref().subcols(n, m).to_owned()))
    }
}

impl Predictor for InputLiftedModel {
    fn input_dim(&self) -> usize {
        self.state_dim
    }
    fn control_dim(&self) -> usize {
        self.control_dim
    }
    fn output_dim(&self) -> usize {
        self.state_dim
    }
    /// Re-lifts `(x_{k+1}, u_{k+1})` at every step: `x_{k+1}` is the identity rows of `K_d^T Psi(x_k, u_k)`.
    fn rollout(&self, x0: &[f64], us: &[f64], steps: usize, out: &mut [f64]) -> Result<(), KoopmanError> {
        let (n, m, md) = (self.state_dim, self.control_dim, self.lifting.dim());
        check_rollout(us, m, out, n, steps)?;
        if x0.len() != n {
            return Err(KoopmanError::DimensionMismatch {
                what: "rollout start state",
                expected: n,
                got: x0.len(),
            });
        }
        let mut s = vec![0.0; n + m];
        let mut psi = vec![0.0; md];
        s[..n].copy_from_slice(x0);
        for k in 0..steps {
            s[n..].copy_from_slice(&us[k * m..(k + 1) * m]);
            self.lifting.lift_checked(&s, &mut psi)?;
            for (i, si) in s[..n].iter_mut().enumerate() {
                *si = psi.iter().enumerate().map(|(j, pj)| self.kt[(i, j)] * pj).sum();
            }
            out[k * n..(k + 1) * n].copy_from_slice(&s[..n]);
        }
        Ok(())
    }
}
