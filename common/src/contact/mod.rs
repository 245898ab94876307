//! Contact distribution: centroid, Fuzzy Entropy, regulation (Algorithm 2), coverage.
//! (Being written: see issue 3.)

/// Errors of contact analysis.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ContactError {}
