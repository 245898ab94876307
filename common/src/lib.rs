//! Swabfleet's maths and wire, with no I/O.
//!
//! Layout:
//! - [`koopman`]: observables (lifting), EDMD-with-control identification with additive, mergeable
//!   statistics, the observables study (Fourier, GMM, SINDy), prediction metrics.
//! - [`control`]: a residual-checked DARE solver, discrete LQR with integral action, the state-adaptive
//!   Koopman LQR (SA-KLQR, the paper's Algorithm 1) and the PID / sliding-mode baselines.
//! - [`contact`]: the pad's force centroid and its error, Fuzzy Entropy, the regulation of the paper's
//!   Algorithm 2, and the coverage a swab achieved.
//! - [`plan`]: zigzag (boustrophedon) sampling plans, sampled at the control rate.
//! - [`learning`]: fleet learning: per-region EDMD statistics from swabs, merged and refitted.
//! - [`trace`]: the per-cycle record of a swab (phase, control mode, trace row).
//! - [`linalg`]: the serialisable dense matrix shared by models, bundles and the wire.
//! - [`settings`]: the binaries' layered settings (defaults, TOML file, `SWAB__*` environment), logging
//!   and progress helpers: the one module that reads files and the environment (at start-up).
//!
//! Every module has its own precise error enum; [`Error`] gathers them for callers that mix modules.

pub mod bundle;
pub mod contact;
pub mod control;
pub mod error;
pub mod koopman;
pub mod learning;
pub mod linalg;
pub mod models;
pub mod plan;
pub mod proto;
pub mod trace;
pub mod settings;

pub use error::Error;
