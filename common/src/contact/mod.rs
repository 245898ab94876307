//! Contact distribution: what the pad says about how the sponge presses, and what to do about it.
//!
//! - `centroid` ([`Centroid`]): the force centroid of a pad frame (paper eq. C) and its error D (eq. D),
//!   with "no contact" as an explicit state.
//! - [`fuzzy`]: Fuzzy Entropy (paper eq. fuzzyEn, in the standard form of Chen et al. 2007), batch and
//!   as an allocation-free sliding-window estimator for the 500 Hz loop.
//! - [`regulation`]: the paper's Algorithm 2 as a pure state machine with hysteresis; it returns
//!   decisions (roll correction, force factor, correction interval, path smoothing) for the agent to apply.
//! - [`coverage`]: rasterises contact footprints onto a grid over the site: covered fraction and the
//!   uniformity (coefficient of variation) of the pressure dose.
//!
//! Frames: the site frame has its origin at a corner of the 10 cm x 10 cm site, x along the pad's
//! columns, y along its rows, z out of the surface, metres.

mod centroid;
pub mod coverage;
pub mod fuzzy;
pub mod regulation;

pub use centroid::{
    centroid, centroid_error, centroid_pad, Centroid, Contact, PadFrame, PAD_CELLS, PAD_PITCH, PAD_SIZE,
};
pub use coverage::{CoverageGrid, CoverageReport, GridSpec, RectFootprint};
pub use fuzzy::{fuzzy_entropy, FuzzyEnParams, SlidingFuzzyEn, Tolerance};
pub use regulation::{Decision, RegulationInput, Regulator, RegulatorConfig, RollAxis};

/// Errors of contact analysis; each names the offending input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ContactError {
    #[error("force cell ({row}, {col}) is not finite ({value}); reject the frame")]
    NonFiniteForce { row: usize, col: usize, value: f64 },
    #[error("{what} has {got} entries but {expected} are required")]
    DimensionMismatch { what: &'static str, expected: usize, got: usize },
    #[error("{what}[{index}] is not finite ({value})")]
    NonFiniteCoordinate { what: &'static str, index: usize, value: f64 },
    #[error("parameter `{name}` = {value} is invalid: {reason}")]
    InvalidParameter { name: &'static str, value: f64, reason: &'static str },
    #[error("series sample {index} is not finite ({value})")]
    NonFiniteSample { index: usize, value: f64 },
    #[error("series of {len} samples is too short for embedding dimension m = {m} (need at least m + 2)")]
    SeriesTooShort { len: usize, m: usize },
    #[error("fuzzy entropy undefined: mean similarity of the {dim}-templates is zero (tolerance r = {r} too small for the series)")]
    UndefinedEntropy { dim: usize, r: f64 },
    #[error("footprint field `{field}` is invalid ({value})")]
    InvalidFootprint { field: &'static str, value: f64 },
}
