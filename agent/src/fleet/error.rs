//! The fleet link's errors: [`FleetError`] stops the link (its state on disk or its Zenoh declarations
//! failed); [`ConfigError`] says which [`super::AgentConfig`] field is wrong; a [`HandlerError`] refuses one
//! message and the link carries on.

use std::path::PathBuf;

use swab_common::proto::{ProtoError, SealError};

/// Errors that stop the fleet link.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error("I/O on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("corrupt state file {path}: {source} (inspect it, or move it aside to start without it)")]
    Corrupt {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("corrupt state in {path}: no queued task with seq {seq}")]
    MissingQueueEntry { path: PathBuf, seq: u64 },
    #[error("zenoh: cannot {what}: {source}")]
    Zenoh {
        what: &'static str,
        #[source]
        source: zenoh::Error,
    },
    #[error("invalid agent config: {0}")]
    Config(#[from] ConfigError),
    #[error("cannot spawn the worker thread: {0}")]
    WorkerSpawn(#[source] std::io::Error),
    #[error("the worker thread panicked")]
    WorkerPanicked,
    #[error("cannot join the worker thread: {0}")]
    WorkerJoin(#[source] tokio::task::JoinError),
}

impl FleetError {
    /// A failed Zenoh call, named by what it was to do.
    pub(crate) fn zenoh(what: &'static str) -> impl FnOnce(zenoh::Error) -> FleetError {
        move |source| FleetError::Zenoh { what, source }
    }
}

/// What is wrong with an [`super::AgentConfig`].
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    Id(#[from] ProtoError),
    #[error("queue_capacity must be at least 1")]
    ZeroQueueCapacity,
    #[error("status_period, outbox_retry and bundle_poll must be non-zero")]
    ZeroPeriod,
}

/// Why one message was refused; logged with the cell and the task, the link carries on.
#[derive(Debug, thiserror::Error)]
pub(crate) enum HandlerError {
    #[error("malformed {what}: {source}")]
    Malformed {
        what: &'static str,
        #[source]
        source: ProtoError,
    },
    #[error("durable state: {0}")]
    State(#[from] FleetError),
    #[error("cannot send the reply: {0}")]
    Reply(#[source] zenoh::Error),
    /// Not sealed by the pinned coordinator key, or a replay: ignored, never answered.
    #[error("not believed: {0}")]
    Seal(#[from] SealError),
}

impl HandlerError {
    pub(crate) fn malformed(what: &'static str) -> impl FnOnce(ProtoError) -> HandlerError {
        move |source| HandlerError::Malformed { what, source }
    }
}
