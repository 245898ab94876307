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
//! - [`models`]: a cell's SA-KLQR model set (one Koopman model and gains per region), validated.
//! - [`region_stats`]: per-region EDMD statistics from swabs, merged across the fleet and refitted into a
//!   better model set.
//! - [`bundle`]: signed model bundles (ed25519), verified before a cell runs them.
//! - [`proto`]: the fleet's wire: versioned JSON messages and their Zenoh key expressions.
//! - [`trace`]: the per-cycle record of a swab (phase, control mode, trace row).
//! - [`linalg`]: the serialisable dense matrix shared by models, bundles and the wire.
//!
//! Settings, logging, progress bars and file hashing are the binaries' side: the `swab-host` crate.
//! Every module has its own precise error enum; [`Error`] gathers them for callers that mix modules.

pub mod bundle;
pub mod contact;
pub mod control;
mod error;
pub mod koopman;
pub mod linalg;
pub mod models;
pub mod plan;
pub mod proto;
pub mod region_stats;
pub mod trace;
pub mod twin;

pub use error::Error;
