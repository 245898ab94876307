//! The coordinator's errors: what went wrong, with the failing layer's error as the source.

use swab_common::bundle::BundleError;
use swab_common::proto::{ProtoError, SealError};

use crate::store::StoreError;

/// Coordinator errors.
#[derive(Debug, thiserror::Error)]
pub enum CoordError {
    #[error("store: {0}")]
    Store(#[from] StoreError),
    #[error("zenoh: {what}: {source}")]
    Zenoh {
        what: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("zenoh config {key} = {value} refused: {source}")]
    ZenohConfig {
        key: String,
        value: String,
        #[source]
        source: zenoh::Error,
    },
    /// A request or message that does not decode or carries a bad identifier.
    #[error("{0}")]
    Proto(#[from] ProtoError),
    #[error("{0}")]
    Bundle(#[from] BundleError),
    /// A message whose seal does not verify, or comes from a key that may not send it.
    #[error("seal refused: {0}")]
    Seal(#[from] SealError),
    /// A message from (or about) a cell that is not enrolled: nothing it says is believed.
    #[error(
        "{plant}/{cell} is not enrolled: its messages are refused (enrol its public key with \
         `swab-coordinator cells enroll {plant} {cell} --key CELL.pub`)"
    )]
    NotEnrolled { plant: String, cell: String },
    /// A sealed message that claims to be about someone or something its signer has no say over.
    #[error("refused: {0}")]
    Impersonation(String),
    /// A state-changing API command not sealed by an enrolled operator.
    #[error("refused: {0}")]
    NotOperator(String),
    /// `run` without `coordinator.signing_key`.
    #[error(
        "the coordinator needs its signing key (coordinator.signing_key): it seals every assignment and \
         acknowledgement, and the cells pin its public key"
    )]
    NoSigningKey,
    /// A well-formed request the coordinator refuses; the text says why and what to do.
    #[error("{0}")]
    Request(String),
    /// The dashboard could not be set up or served.
    #[error("dashboard: {0}")]
    Dashboard(String),
}

impl CoordError {
    /// A Zenoh failure while doing `what`.
    pub(crate) fn zenoh(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> CoordError {
        let what = what.into();
        move |source| CoordError::Zenoh { what, source }
    }
}
