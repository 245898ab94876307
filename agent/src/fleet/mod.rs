//! The agent's link to the fleet over Zenoh (keys and messages in [`swab_common::proto`]).
//!
//! [`run`] holds a liveliness token, publishes status on change and at [`AgentConfig::status_period`],
//! answers the assignment queryable, keeps the accepted queue and the result outbox on disk
//! ([`durable`]), executes the queue on a blocking worker thread through a [`SwabExecutor`] (also while
//! the coordinator is away), retries the outbox until each result is acknowledged, and fetches, verifies
//! and switches in bundles between swabs, keeping the old one and reporting the refusal otherwise.
//! It also serves the cell's swab recordings in bounded chunks ([`recordings`]).
//!
//! Each message is parsed into a request and applied by its own handler (`handlers/`); a bad or failing
//! message is logged and refused, and the link goes on. Only a stop, a failed declaration or a durable
//! write the worker could not make ends [`run`].

mod config;
pub mod durable;
mod error;
pub mod executor;
mod handlers;
mod link;
mod live;
mod oplog;
pub mod recordings;
mod shared;
pub mod status_file;
mod telemetry;
mod worker;

use std::time::{SystemTime, UNIX_EPOCH};

use swab_common::bundle::VerifiedBundle;
use swab_common::proto::{LearningStats, Outcome, ResultMetrics, TaskAssignment, TaskRef, PROTO_VERSION};

pub use config::AgentConfig;
pub use error::{ConfigError, FleetError};
pub use link::run;
pub use live::Live;

/// How [`run`] is asked to stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shutdown {
    Run,
    /// Take no new task; let the swab in flight finish, or retract it once [`AgentConfig::stop_timeout`]
    /// has passed; keep the unstarted queue on disk; wait up to [`AgentConfig::stop_flush`] for the
    /// outbox's acknowledgements; leave.
    Graceful,
    /// A graceful stop that retracts the swab in flight now rather than at the stop timeout (a second
    /// SIGTERM or Ctrl-C).
    Retract,
    /// Leave at once, as if the process died: nothing more is written; the swab in flight is reported
    /// incomplete at the next start.
    Abort,
}

/// What executing one fleet task produced: the result the coordinator gets, and what the link does with
/// the rest (learning statistics published, a fault latched).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskOutcome {
    pub outcome: Outcome,
    pub metrics: Option<ResultMetrics>,
    /// The swab's learning statistics (EDMD sums per region) in their compact form
    /// ([`swab_common::region_stats::compact`]), published on the learning key.
    pub learning: Option<Vec<u8>>,
    /// A latched fault: the cell refuses new tasks until restarted.
    pub fault: Option<String>,
    /// The canary guard stopped the swab on a bundle on trial; it was redone on the previous bundle
    /// ([`swab_common::proto::ResultReport::canary_guard`]).
    pub canary_guard: Option<String>,
}

/// Runs one swab; called on the agent's blocking worker thread, never on the async runtime.
pub trait SwabExecutor<P>: Send + 'static {
    fn execute(
        &mut self,
        task: &TaskAssignment,
        bundle: Option<&VerifiedBundle<P>>,
        live: &Live,
    ) -> TaskOutcome;
}

/// Any `FnMut(task, bundle, live) -> TaskOutcome` is an executor (a wrapper around another, for one).
impl<P, F> SwabExecutor<P> for F
where
    F: FnMut(&TaskAssignment, Option<&VerifiedBundle<P>>, &Live) -> TaskOutcome + Send + 'static,
{
    fn execute(
        &mut self,
        task: &TaskAssignment,
        bundle: Option<&VerifiedBundle<P>>,
        live: &Live,
    ) -> TaskOutcome {
        self(task, bundle, live)
    }
}

impl TaskOutcome {
    /// The message that carries this swab's learning statistics (if it has any) from `plant/cell` to the
    /// coordinator: attempt `task` of a `tool_type` swab run on bundle `bundle_version`.
    pub fn learning_message(
        &self,
        (plant, cell, tool_type): (&str, &str, &str),
        task: TaskRef,
        bundle_version: Option<u64>,
    ) -> Option<LearningStats> {
        let stats = self.learning.clone()?;
        Some(LearningStats {
            proto: PROTO_VERSION,
            plant: plant.into(),
            cell: cell.into(),
            tool_type: tool_type.into(),
            task,
            bundle_version,
            stats,
        })
    }
}

pub fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

fn now_s() -> i64 {
    (now_ms() / 1000) as i64
}
