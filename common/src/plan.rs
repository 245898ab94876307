//! Zigzag sampling plans. (Being written: see issue 3.)

/// Errors of plan construction and validation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {}
