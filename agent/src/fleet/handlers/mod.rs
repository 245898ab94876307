//! What the fleet link receives, parsed into a [`Request`] and applied by one handler per file: an
//! assignment query ([`assign`]), a result acknowledgement ([`ack`]), a fault clearing ([`clear`]), a bundle
//! announcement or poll ([`bundle`]), the worker's news and the periodic ticks ([`publish`]); the start's reconciliation with
//! the coordinator is [`reconcile`]. A request that fails is refused and logged with the cell and the task
//! ([`super::link::Link::handle`]); it never stops the link.

mod ack;
pub(super) mod assign;
pub(super) mod bundle;
mod clear;
pub(super) mod publish;
pub(super) mod reconcile;

use swab_common::bundle::BundlePayload;
use swab_common::proto::TelemetrySample;

pub(super) use ack::Ack;
pub(super) use assign::Assign;
pub(super) use bundle::Announce;
pub(super) use clear::Clear;

use super::error::HandlerError;
use super::link::Link;
use super::worker::WorkerEvent;

/// One thing the link was asked to do.
pub(super) enum Request {
    /// A coordinator offers a task (the assignment queryable); boxed, as the task is large.
    Assign(Box<Assign>),
    /// The coordinator committed a result.
    Ack(Ack),
    /// An operator clears the latched fault (relayed by the coordinator).
    Clear(Box<Clear>),
    /// A new bundle was announced for our tool type.
    Announce(Announce),
    /// Time to ask for the current bundle (announcements can be missed).
    PollBundle,
    /// News from the worker thread.
    Worker(WorkerEvent),
    /// A telemetry sample from the swab in flight.
    Telemetry(TelemetrySample),
    /// Time to publish the status again.
    StatusTick,
    /// Time to resend the unacknowledged results.
    OutboxTick,
}

impl Request {
    /// What the request is, for the log.
    pub fn name(&self) -> &'static str {
        match self {
            Request::Assign(_) => "assignment",
            Request::Ack(_) => "result ack",
            Request::Clear(_) => "fault clear",
            Request::Announce(_) => "bundle announcement",
            Request::PollBundle => "bundle poll",
            Request::Worker(_) => "worker event",
            Request::Telemetry(_) => "telemetry",
            Request::StatusTick => "status tick",
            Request::OutboxTick => "outbox tick",
        }
    }

    /// The task (idempotency key) or bundle the request is about, when it names one.
    pub fn subject(&self) -> Option<String> {
        match self {
            Request::Assign(a) => a.task().map(String::from),
            Request::Ack(a) => a.task().map(String::from),
            Request::Announce(a) => a.version().map(|v| format!("bundle v{v}")),
            Request::Worker(WorkerEvent::Learning(s)) => {
                Some(format!("{}#{}", s.task.task_id, s.task.attempt))
            }
            Request::Telemetry(s) => Some(format!("{}#{}", s.task.task_id, s.task.attempt)),
            Request::Clear(_)
            | Request::PollBundle
            | Request::Worker(_)
            | Request::StatusTick
            | Request::OutboxTick => None,
        }
    }

    pub async fn apply<P: BundlePayload + Send + Sync + 'static>(
        self,
        link: &mut Link<P>,
    ) -> Result<(), HandlerError> {
        match self {
            Request::Assign(cmd) => (*cmd).apply(link).await,
            Request::Ack(cmd) => cmd.apply(link),
            Request::Clear(cmd) => (*cmd).apply(link).await,
            Request::Announce(cmd) => cmd.apply(link).await,
            Request::PollBundle => {
                bundle::poll(link).await;
                Ok(())
            }
            Request::Worker(event) => {
                publish::worker_event(link, event).await;
                Ok(())
            }
            Request::Telemetry(sample) => {
                publish::telemetry(link, &sample).await;
                Ok(())
            }
            Request::StatusTick => {
                link.check_session().await;
                link.publish_status = true;
                Ok(())
            }
            Request::OutboxTick => {
                publish::outbox_tick(link);
                Ok(())
            }
        }
    }
}
