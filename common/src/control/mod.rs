//! Control: what turns a (regional) Koopman model into a force command.
//!
//! Layout:
//! - [`dare`]: a residual-checked solver of the discrete algebraic Riccati equation (structured doubling,
//!   refined by Newton–Hewer steps) that diagnoses non-stabilisable pairs and unit-circle modes.
//! - `lqr` ([`design_tracking_lqr`]): validation of the weights, discrete LQR with integral action on the
//!   force error and the model's steady-state reference gain (the paper's eq. u_k), in deviation
//!   coordinates around an operating point.
//! - `saklqr` ([`SaKlqr`]): the state-adaptive Koopman LQR of the paper's Algorithm 1 — regions whose gains
//!   are computed offline, nearest-centre selection (eq. k1), beta-buffered blending (eq. k2), saturation,
//!   rate limits, anti-windup and the quaternion roll increment (eq. q). Its `step` never allocates and
//!   never solves a DARE.
//! - [`pid`]: the PID baseline (filtered derivative, back-calculation anti-windup) and Ziegler–Nichols tuning
//!   from a relay experiment.
//! - [`smc`]: the paper's sliding-mode baseline with a boundary layer.
//! - `preview` ([`design_preview`]): the optional constrained reference preview of SA-KLQR — the region's
//!   LQR cost over a horizon that sees the future reference, under the input bounds (a box QP per step,
//!   solved allocation-free).
//!
//! Synthesis (offline) fails with a [`ControlError`]; a run-time `step` fails with a small `Copy` [`Fault`] and
//! then writes no command.

// `!(x < y)` is deliberate throughout: it is true for NaN, which must be rejected, unlike `x >= y`.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Index loops mirror the matrix equations (rows i, columns j of flat row-major gains) they implement.
#![allow(clippy::needless_range_loop)]

pub mod dare;
mod lqr;
pub mod pid;
mod preview;
mod saklqr;
pub mod smc;

pub use dare::{solve_dare, DareOptions, DareSolution};
pub use lqr::{design_tracking_lqr, LqrGains, TrackingWeights};
pub use pid::{
    relay_ultimate_gain, ziegler_nichols, Pid, PidConfig, PidGains, ScalarCmd, ScalarObs, UltimateGain,
    ZnRule,
};
pub use preview::{design_preview, BoxQp, PreviewDesign, QpOutcome, MAX_PREVIEW_HORIZON};
pub use saklqr::{Cmd, Obs, RegionSpec, SaKlqr, SaKlqrBuilder, SaKlqrConfig};
pub use smc::{Smc, SmcConfig, SmcObs};

/// Errors of controller synthesis and configuration (offline work; never raised by a run-time `step`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    #[error("{name} is {rows}x{cols}, expected {expected_rows}x{expected_cols}")]
    Dimension { name: &'static str, rows: usize, cols: usize, expected_rows: usize, expected_cols: usize },
    #[error("{name} entry ({row}, {col}) is not finite ({value})")]
    NonFinite { name: &'static str, row: usize, col: usize, value: f64 },
    #[error("{name} is not symmetric: entries ({row}, {col}) and ({col}, {row}) differ by {difference:e}")]
    NotSymmetric { name: &'static str, row: usize, col: usize, difference: f64 },
    #[error("{name} must be positive semidefinite but its smallest eigenvalue is {min_eigenvalue:e}")]
    NotPositiveSemidefinite { name: &'static str, min_eigenvalue: f64 },
    #[error("{name} must be positive definite but its smallest eigenvalue is {min_eigenvalue:e}")]
    NotPositiveDefinite { name: &'static str, min_eigenvalue: f64 },
    #[error(
        "(A, B) is not stabilisable: eigenvalue {index} of A, {re:.6}{im:+.6}i (modulus {modulus:.6}), is \
         uncontrollable (PBH smallest singular value {pbh_sigma:e}); add an input that reaches this mode"
    )]
    NotStabilisable { index: usize, re: f64, im: f64, modulus: f64, pbh_sigma: f64 },
    #[error(
        "eigenvalue {index} of A, {re:.6}{im:+.6}i (modulus {modulus:.6}), lies on the unit circle and is not \
         seen by Q (PBH smallest singular value {pbh_sigma:e}): the Riccati equation has no stabilising \
         solution; weight this mode in Q"
    )]
    UnobservableUnitCircleMode { index: usize, re: f64, im: f64, modulus: f64, pbh_sigma: f64 },
    #[error("closed-loop spectral radius {spectral_radius} is not below 1 - {tolerance:e}: no stabilising solution")]
    ClosedLoopNotStable { spectral_radius: f64, tolerance: f64 },
    #[error("{stage} did not converge in {iterations} iterations (last relative change {change:e})")]
    NotConverged { stage: &'static str, iterations: usize, change: f64 },
    #[error("DARE relative residual {residual:e} exceeds the tolerance {tolerance:e}")]
    ResidualTooLarge { residual: f64, tolerance: f64 },
    #[error("{what}: eigen/singular value decomposition failed to converge")]
    Decomposition { what: &'static str },
    #[error("invalid parameter {name} = {value}: {reason}")]
    InvalidParameter { name: &'static str, value: f64, reason: &'static str },
    #[error(
        "the reference cannot be tracked at steady state: [A - I, B; C, 0] leaves a residual {residual:e} \
         (rank {rank}, needs {needed}); the model has a zero at z = 1 or too few inputs"
    )]
    ReferenceNotTrackable { residual: f64, rank: usize, needed: usize },
    #[error("SA-KLQR needs at least one region")]
    NoRegions,
    #[error("region {index}: {what} has length {got}, expected {expected}")]
    RegionShape { index: usize, what: &'static str, got: usize, expected: usize },
    #[error("region {index}: {source}")]
    Region { index: usize, source: Box<ControlError> },
    #[error("ultimate-gain experiment failed: {reason}")]
    NoSustainedOscillation { reason: &'static str },
}

/// Why a run-time `step` refused to produce a command. Small and `Copy` so the 500 Hz loop can latch it.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Fault {
    #[error("observation {field}[{index}] is not finite ({value})")]
    NonFinite { field: &'static str, index: usize, value: f64 },
    #[error("observation {field} has length {got}, expected {expected}")]
    Dimension { field: &'static str, got: usize, expected: usize },
    #[error("observation quaternion is not a finite unit quaternion")]
    BadOrientation,
}

/// Checks every entry of `m` for finiteness, naming the first offender.
pub(crate) fn check_finite(name: &'static str, m: faer::MatRef<'_, f64>) -> Result<(), ControlError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            let value = m[(i, j)];
            if !value.is_finite() {
                return Err(ControlError::NonFinite { name, row: i, col: j, value });
            }
        }
    }
    Ok(())
}

/// Checks the shape of `m`.
pub(crate) fn check_shape(
    name: &'static str,
    m: faer::MatRef<'_, f64>,
    expected_rows: usize,
    expected_cols: usize,
) -> Result<(), ControlError> {
    if m.nrows() != expected_rows || m.ncols() != expected_cols {
        return Err(ControlError::Dimension {
            name,
            rows: m.nrows(),
            cols: m.ncols(),
            expected_rows,
            expected_cols,
        });
    }
    Ok(())
}

/// Checks a model (A n x n, B n x m, C p x n): shapes agree and every entry is finite; returns (n, m, p).
pub(crate) fn check_model(
    a: faer::MatRef<'_, f64>,
    b: faer::MatRef<'_, f64>,
    c: faer::MatRef<'_, f64>,
) -> Result<(usize, usize, usize), ControlError> {
    let (n, m, p) = (a.nrows(), b.ncols(), c.nrows());
    check_shape("A", a, n, n)?;
    check_shape("B", b, n, m)?;
    check_shape("C", c, p, n)?;
    check_finite("A", a)?;
    check_finite("B", b)?;
    check_finite("C", c)?;
    Ok((n, m, p))
}

/// Checks a slice of a run-time observation: length, then finiteness.
#[inline]
pub(crate) fn check_obs(field: &'static str, v: &[f64], expected: usize) -> Result<(), Fault> {
    if v.len() != expected {
        return Err(Fault::Dimension { field, got: v.len(), expected });
    }
    for (index, &value) in v.iter().enumerate() {
        if !value.is_finite() {
            return Err(Fault::NonFinite { field, index, value });
        }
    }
    Ok(())
}
