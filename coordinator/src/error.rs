//! The coordinator's errors: what went wrong, with the failing layer's error as the source.

use swab_common::bundle::BundleError;
use swab_common::proto::ProtoError;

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
    /// A well-formed request the coordinator refuses; the text says why and what to do.
    #[error("{0}")]
    Request(String),
}

impl CoordError {
    /// A Zenoh failure while doing `what`.
    pub(crate) fn zenoh(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> CoordError {
        let what = what.into();
        move |source| CoordError::Zenoh { what, source }
    }
}
