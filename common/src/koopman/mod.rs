//! Koopman identification: observables (lifting), EDMD with control, the observables study, metrics.
//! (Being written: see issue 2.)

/// Errors of Koopman identification.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KoopmanError {}
