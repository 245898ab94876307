//! The worker thread: executes the accepted queue in order through the [`SwabExecutor`], switching a
//! pending bundle in only between swabs, and tells the link what changed ([`WorkerEvent`]).

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use swab_common::bundle::BundlePayload;
#[cfg(test)]
use swab_common::bundle::VerifiedBundle;
use swab_common::proto::{LearningStats, Outcome, TaskRef};
use tokio::sync::mpsc;

use super::durable::{result_for, QueueEntry};
use super::shared::{lock, LatchedFault, Shared};
use super::{now_ms, oplog, FleetError, Live, SwabExecutor};

/// What the worker tells the link.
#[derive(Debug)]
pub(super) enum WorkerEvent {
    StatusChanged,
    /// An offer is next: reconcile the queue with the coordinator before it starts.
    Recheck,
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
    // The queue entry waiting for its confirmation, and when the worker asked for it.
    let mut asked: Option<(u64, u64)> = None;
    loop {
        if shared.aborting() || shared.graceful.load(Ordering::SeqCst) {
            return Ok(());
        }
        // Between swabs: switch in a verified pending bundle.
        let bundle = {
            let mut b = lock(&shared.bundles);
            if let Some((v, envelope)) = b.pending.take() {
                lock(&shared.state).save_bundle(&shared.cfg.tool_type, &envelope)?;
                oplog::bundle_switched(&shared.cfg, v.manifest.version);
                b.current = Some((v, envelope));
                let _ = events.send(WorkerEvent::StatusChanged);
            }
            b.current.as_ref().map(|(v, _)| v.clone())
        };
        // A latched fault stops the cell's work: no swab starts until a person clears the fault (the
        // queue stays on disk and the status says faulted).
        if let Some(latched) = lock(&shared.fault).clone() {
            if hand_back_queue(&shared, &latched.fault)? > 0 {
                let _ = events.send(WorkerEvent::ResultReady);
                let _ = events.send(WorkerEvent::StatusChanged);
            }
            let s = lock(&shared.state);
            let _ = shared.wake.wait_timeout(s, Duration::from_millis(100));
            continue;
        }
        let next = {
            let s = lock(&shared.state);
            let next = if shared.started.load(Ordering::SeqCst) { s.next_unstarted().cloned() } else { None };
            match next {
                Some(e) if !confirmed(&shared, &e, &mut asked, &events) => {
                    let _ = shared.wake.wait_timeout(s, Duration::from_millis(100));
                    continue;
                }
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
            let version = bundle.as_ref().map(|b| b.manifest.version);
            s.mark_started(next.seq, now_ms(), version)?;
            oplog::task_started(&shared.cfg, &next.task, version, s.queue_len().saturating_sub(1));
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
        let cfg = &shared.cfg;
        let learning = out.learning_message(
            (cfg.plant.as_str(), cfg.cell.as_str(), cfg.tool_type.as_str()),
            task_ref.clone(),
            version,
        );
        let mut report =
            result_for(&next.task, Some(started_at), now_ms(), version, out.metrics, out.outcome);
        report.canary_guard = out.canary_guard;
        oplog::task_ended(&shared.cfg, &report);
        lock(&shared.state).finish(next.seq, report)?;
        *lock(&shared.in_flight) = None;
        if let Some(fault) = out.fault {
            let queued = lock(&shared.state).queue_len();
            tracing::error!(
                plant = %shared.cfg.plant, cell = %shared.cfg.cell, task = %task_ref.task_id,
                attempt = task_ref.attempt, queued,
                "fault latched: {fault}; the cell starts no further swab until a person clears the fault \
                 (inspect the cell, then `swabctl cell clear {} {} --reason TEXT`, or restart the agent)",
                shared.cfg.plant, shared.cfg.cell
            );
            *lock(&shared.fault) = Some(LatchedFault { fault, since_ms: now_ms(), task: task_ref.clone() });
        }
        if let Some(m) = learning {
            let _ = events.send(WorkerEvent::Learning(m));
        }
        let _ = events.send(WorkerEvent::ResultReady);
        let _ = events.send(WorkerEvent::StatusChanged);
    }
}

/// Whether `entry` may start: a reconcile sent after the worker asked for it was answered (and dropped
/// the entry if the coordinator took it back), or none could be answered and the entry is fresh
/// (accepted within [`AgentConfig::offer_recheck`]: the cell runs it autonomously). Otherwise asks the
/// link for a reconcile (one at a time) and says no.
///
/// [`AgentConfig::offer_recheck`]: super::AgentConfig::offer_recheck
fn confirmed<P>(
    shared: &Shared<P>,
    entry: &QueueEntry,
    asked: &mut Option<(u64, u64)>,
    events: &mpsc::UnboundedSender<WorkerEvent>,
) -> bool {
    let now = now_ms();
    let asked_at = match *asked {
        Some((seq, at)) if seq == entry.seq => at,
        _ => {
            *asked = Some((entry.seq, now));
            now
        }
    };
    let bound = shared.cfg.offer_recheck.as_millis() as u64;
    let stale = entry.accepted_at_ms.is_none_or(|at| now.saturating_sub(at) > bound);
    let answered = shared.reconciled_at_ms.load(Ordering::SeqCst) >= asked_at;
    let tried = shared.reconcile_tried_ms.load(Ordering::SeqCst) >= asked_at;
    if answered || (tried && !stale) {
        *asked = None;
        return true;
    }
    if !shared.recheck_asked.swap(true, Ordering::SeqCst) {
        let _ = events.send(WorkerEvent::Recheck);
    }
    false
}

/// Gives every unstarted task of the queue back to the coordinator (an outbox entry `HandedBack` each, so
/// it is offered to another cell); returns how many.
fn hand_back_queue<P: BundlePayload>(shared: &Shared<P>, fault: &str) -> Result<usize, FleetError> {
    let mut s = lock(&shared.state);
    let mut n = 0;
    while let Some(entry) = s.next_unstarted().cloned() {
        let reason = format!("not started: the cell's fault latched ({fault})");
        let report = result_for(&entry.task, None, now_ms(), None, None, Outcome::HandedBack { reason });
        oplog::task_ended(&shared.cfg, &report);
        s.finish(entry.seq, report)?;
        n += 1;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicUsize;

    use swab_common::proto::{TaskAssignment, Validate};

    use super::*;
    use crate::fleet::durable::tests::task;
    use crate::fleet::handlers::assign::tests::{shared, Gain};
    use crate::fleet::TaskOutcome;

    /// Faults on its first swab, completes any other; counts the swabs it was asked to run.
    struct FaultsFirst(Arc<AtomicUsize>);

    impl SwabExecutor<Gain> for FaultsFirst {
        fn execute(&mut self, _: &TaskAssignment, _: Option<&VerifiedBundle<Gain>>, _: &Live) -> TaskOutcome {
            let n = self.0.fetch_add(1, Ordering::SeqCst);
            let fault = (n == 0).then(|| "force 31.2 N exceeds the limit 25.0 N (in Track)".to_string());
            TaskOutcome {
                outcome: match &fault {
                    Some(f) => Outcome::Incomplete { reason: f.clone() },
                    None => Outcome::Incomplete { reason: "test swab".into() },
                },
                metrics: None,
                learning: None,
                fault,
                canary_guard: None,
            }
        }
    }

    #[test]
    fn a_latched_fault_stops_the_queue() {
        let dir = tempfile::tempdir().unwrap();
        let shared = Arc::new(shared(dir.path()));
        {
            let mut s = lock(&shared.state);
            for n in 0..3 {
                s.enqueue(task(n), now_ms()).unwrap();
            }
        }
        shared.started.store(true, Ordering::SeqCst);
        // No link in this test: every start counts as confirmed by the coordinator.
        shared.reconciled_at_ms.store(u64::MAX, Ordering::SeqCst);
        let runs = Arc::new(AtomicUsize::new(0));
        let (tx, _rx) = mpsc::unbounded_channel();
        let worker = {
            let (shared, runs) = (shared.clone(), runs.clone());
            std::thread::spawn(move || run(shared, FaultsFirst(runs), tx, Live::none()))
        };
        // The first swab faults; give the worker ample time (many 100 ms polls) to start another.
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while lock(&shared.fault).is_none() && std::time::Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(600));
        shared.abort.store(true, Ordering::SeqCst);
        shared.wake.notify_all();
        worker.join().unwrap().unwrap();
        assert!(lock(&shared.fault).is_some(), "the fault latched");
        assert_eq!(runs.load(Ordering::SeqCst), 1, "no swab may start on a latched cell");
        let s = lock(&shared.state);
        assert_eq!(s.queue_len(), 0, "the unstarted tasks left the queue");
        let handed: Vec<_> = s
            .outbox()
            .filter(|r| matches!(r.outcome, Outcome::HandedBack { .. }))
            .map(|r| &r.task_id)
            .collect();
        assert_eq!(handed, ["t1", "t2"], "each unstarted task handed back once, in order");
        assert!(s.outbox().all(|r| r.validate().is_ok()), "every outbox entry is a valid report");
        drop(s);
        assert!(matches!(shared.status().state, swab_common::proto::CellState::Faulted { .. }));
    }
}
