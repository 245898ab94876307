//! Koopman identification: observables (lifting), EDMD with control, the observables study, metrics.
//!
//! Layout:
//! - [`observables`]: serialisable lifting specs ([`LiftingSpec`]) compiled into an allocation-free
//!   [`Lifting`] (identity first, so `C` can read the state back), state standardisation, delay stacks.
//! - [`centres`]: seeded RBF centre placement (k-means++, range sampling, GMM by EM) and width rules.
//! - [`edmd`]: the additive, mergeable, serialisable sufficient statistics ([`EdmdAccumulator`]) of
//!   EDMD with control (Korda & Mezic 2018), the rank-revealing fit and the [`KoopmanModel`]; the
//!   paper's input-lifted form `K_d = G^+ A_EDMD` ([`InputLiftedModel`]).
//! - [`sindy`]: sequentially thresholded least squares over the same statistics.
//! - [`metrics`]: one-step and n-step prediction on held-out data, RMSE / MAE / R^2 per output.

pub mod centres;
pub mod edmd;
pub(crate) mod fastexp;
mod lifting_box;
pub mod metrics;
pub mod observables;
pub mod sindy;

pub use centres::{Gmm, Placement, WidthRule};
pub use edmd::{
    EdmdAccumulator, EdmdConfig, FitOptions, FitReport, InputLiftedModel, KoopmanModel, OutputKind,
};
pub use lifting_box::{lift_in_box, lifting_box, LIFTING_BOX_STD};
pub use metrics::{Evaluation, OutputMetrics};
pub use observables::{DelayStack, Lifting, LiftingSpec, ObservableSpec, Scaler};
pub use sindy::{SindyOptions, SindyReport};

use crate::linalg::DMatError;

/// Errors of Koopman identification. Every variant names the offending input and index or dimension.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KoopmanError {
    #[error(
        "{what}: sample {sample}, component {index} is not finite ({value}); drop or repair that sample"
    )]
    NonFinite { what: &'static str, sample: usize, index: usize, value: f64 },
    #[error("{what}: expected dimension {expected}, got {got}")]
    DimensionMismatch { what: &'static str, expected: usize, got: usize },
    #[error(
        "too few samples: {samples} for a regression of dimension {needed}; collect more data or regularise"
    )]
    TooFewSamples { samples: u64, needed: usize },
    #[error(
        "Gram matrix is singular: numerical rank {rank} of {dim} (relative tolerance {rel_tol:e}); \
         remove redundant observables, add Tikhonov regularisation or allow a rank-deficient pseudo-inverse"
    )]
    SingularGram { rank: usize, dim: usize, rel_tol: f64 },
    #[error(
        "Gram matrix is ill-conditioned: condition number {condition:e} exceeds {max:e}; \
         rescale the data, regularise or raise the limit"
    )]
    IllConditioned { condition: f64, max: f64 },
    #[error("cannot merge accumulators: {reason}")]
    IncompatibleMerge { reason: String },
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
    #[error("the SVD of the {what} did not converge")]
    SvdFailed { what: &'static str },
    #[error("serialised matrix {what}: {source}")]
    Matrix { what: &'static str, source: DMatError },
}

/// Checks that every entry of a row-major sample array is finite, naming the first bad one.
pub(crate) fn check_finite(what: &'static str, data: &[f64], dim: usize) -> Result<(), KoopmanError> {
    match data.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(KoopmanError::NonFinite {
            what,
            sample: i / dim.max(1),
            index: i % dim.max(1),
            value: data[i],
        }),
    }
}

/// Checks a row-major array's length against `rows * dim` (and that `dim` divides it when rows is None).
pub(crate) fn check_rows(
    what: &'static str,
    data: &[f64],
    dim: usize,
    rows: usize,
) -> Result<(), KoopmanError> {
    if data.len() != rows * dim {
        return Err(KoopmanError::DimensionMismatch { what, expected: rows * dim, got: data.len() });
    }
    Ok(())
}

/// The number of rows of a row-major array of rows of `dim`, or a mismatch error.
pub(crate) fn row_count(what: &'static str, data: &[f64], dim: usize) -> Result<usize, KoopmanError> {
    if dim == 0 {
        return Err(KoopmanError::DimensionMismatch { what, expected: 1, got: 0 });
    }
    if data.len() % dim != 0 {
        let rows = data.len() / dim;
        return Err(KoopmanError::DimensionMismatch { what, expected: (rows + 1) * dim, got: data.len() });
    }
    Ok(data.len() / dim)
}
