//! The worker thread: executes the accepted queue in order through the [`SwabExecutor`], switching a
//! pending bundle in only between swabs, and tells the link what changed ([`WorkerEvent`]).

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use swab_common::bundle::BundlePayload;
use swab_common::proto::{LearningStats, TaskRef, PROTO_VERSION};
use tokio::sync::mpsc;

use super::durable::result_for;
use super::shared::{lock, Shared};
use super::{now_ms, FleetError, Live, SwabExecutor};

/// What the worker tells the link.
#[derive(Debug)]
pub(super) enum WorkerEvent {
    StatusChanged,
    ResultReady,
    Learning(LearningStats),
}

/// Runs until a stop is asked; an error is a durable-state write that failed, which stops the link.
pub(super) fn run<P: BundlePayload + Send + Sync + 'static, E: SwabExecutor<P>>(
    shared: Arc<Shared<P>>,
    mut executor: E,
    events: mpsc::UnboundedSender<WorkerEvent>,
    live: Live,
) -> Result<(), FleetError> {
    loop {
        if shared.aborting() || shared.graceful.load(Ordering::SeqCst) {
            return Ok(());
        }
        // Between swabs: switch in a verified pending bundle.
        let bundle = {
            let mut b = lock(&shared.bundles);
            if let Some((v, envelope)) = b.pending.take() {
                lock(&shared.state).save_bundle(&shared.cfg.tool_type, &envelope)?;
                b.current = Some((v, envelope));
                let _ = events.send(WorkerEvent::StatusChanged);
            }
            b.current.as_ref().map(|(v, _)| v.clone())
        };
        let next = {
            let s = lock(&shared.state);
            let next = if shared.started.load(Ordering::SeqCst) { s.next_unstarted().cloned() } else { None };
            match next {
                Some(e) => e,
                None => {
                    let _ = shared.wake.wait_timeout(s, Duration::from_millis(100));
                    continue;
                }
            }
        };
        {
            let mut s = lock(&shared.state);
            if shared.aborting() {
                return Ok(());
            }
            s.mark_started(next.seq, now_ms())?;
        }
        let started_at = now_ms();
        let task_ref = TaskRef { task_id: next.task.task_id.clone(), attempt: next.task.attempt };
        *lock(&shared.in_flight) = Some(task_ref.clone());
        let _ = events.send(WorkerEvent::StatusChanged);
        let out = executor.execute(&next.task, bundle.as_deref(), &live);
        if shared.aborting() {
            return Ok(()); // died mid-swab: the queue file still says "started"
        }
        let version = bundle.as_ref().map(|b| b.manifest.version);
        let report = result_for(&next.task, Some(started_at), now_ms(), version, out.metrics, out.outcome);
        lock(&shared.state).finish(next.seq, report)?;
        *lock(&shared.in_flight) = None;
        if let Some(fault) = out.fault {
            *lock(&shared.fault) = Some(fault);
        }
        if let Some(stats) = out.learning {
            let _ = events.send(WorkerEvent::Learning(LearningStats {
                proto: PROTO_VERSION,
                plant: shared.cfg.plant.clone(),
                cell: shared.cfg.cell.clone(),
                tool_type: shared.cfg.tool_type.clone(),
                task: task_ref,
                bundle_version: version,
                stats,
            }));
        }
        let _ = events.send(WorkerEvent::ResultReady);
        let _ = events.send(WorkerEvent::StatusChanged);
    }
}
