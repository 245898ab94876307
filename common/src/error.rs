//! The crate-level error: one variant per module, each wrapping that module's precise enum.

/// Any error of this crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("koopman: {0}")]
    Koopman(#[from] crate::koopman::KoopmanError),
    #[error("control: {0}")]
    Control(#[from] crate::control::ControlError),
    #[error("contact: {0}")]
    Contact(#[from] crate::contact::ContactError),
    #[error("plan: {0}")]
    Plan(#[from] crate::plan::PlanError),
}
