//! The state the link's handlers and the worker thread share ([`Shared`]): the durable queue and outbox,
//! the current and pending bundles, the swab in flight, the latched fault and the stop flags.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use swab_common::bundle::{BundlePayload, VerifiedBundle};
use swab_common::proto::{
    AgentStatus, BundleRef, BundleRefusalReport, CellState, Sealer, TaskRef, FAULT_NEXT_STEP, PROTO_VERSION,
};

use super::durable::DurableState;
use super::{now_ms, AgentConfig};

/// A verified bundle with the signed envelope it came in (saved on disk when switched in).
pub(super) type HeldBundle<P> = (Arc<VerifiedBundle<P>>, Vec<u8>);

/// The bundle the swabs run, the one waiting for the next gap between swabs, and the last refusal.
pub(super) struct Bundles<P> {
    pub current: Option<HeldBundle<P>>,
    pub pending: Option<HeldBundle<P>>,
    pub refusal: Option<BundleRefusalReport>,
}

impl<P> Bundles<P> {
    /// The newest version known (pending or current).
    pub fn newest(&self) -> Option<&VerifiedBundle<P>> {
        self.pending.as_ref().or(self.current.as_ref()).map(|(b, _)| b.as_ref())
    }
}

/// A safety fault that latched: what, when and in which swab. Only a person clears it.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct LatchedFault {
    pub fault: String,
    pub since_ms: u64,
    pub task: TaskRef,
}

pub(super) struct Shared<P> {
    pub cfg: AgentConfig,
    pub state: Mutex<DurableState>,
    /// Wakes the worker: a task queued, a bundle pending, the start reconciled, a stop asked.
    pub wake: Condvar,
    pub bundles: Mutex<Bundles<P>>,
    pub in_flight: Mutex<Option<TaskRef>>,
    pub fault: Mutex<Option<LatchedFault>>,
    pub abort: AtomicBool,
    /// A graceful stop is under way: no new task is accepted or started.
    pub graceful: AtomicBool,
    /// The graceful stop's time ran out: the swab in flight retracts (read by the executor through [`Live`]).
    ///
    /// [`Live`]: super::Live
    pub retract: Arc<AtomicBool>,
    /// Set once the start is reconciled with the coordinator (or it did not answer): the worker may run.
    pub started: AtomicBool,
    /// Seals what this cell sends with its own key.
    pub sealer: Sealer,
    /// The worker waits for a reconcile before starting a stale offer: asked, not yet sent by the link.
    pub recheck_asked: AtomicBool,
    /// When the last reconcile the coordinator answered was sent (unix ms; 0: never).
    pub reconciled_at_ms: AtomicU64,
    /// When the last reconcile was sent, answered or not (unix ms; 0: never).
    pub reconcile_tried_ms: AtomicU64,
    seq: AtomicU64,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding the lock leaves consistent data here (every write is done file-first).
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl<P: BundlePayload> Shared<P> {
    pub fn new(cfg: AgentConfig, state: DurableState, bundles: Bundles<P>) -> Self {
        Shared {
            sealer: Sealer::new(cfg.identity.clone()),
            cfg,
            state: Mutex::new(state),
            wake: Condvar::new(),
            bundles: Mutex::new(bundles),
            in_flight: Mutex::new(None),
            fault: Mutex::new(None),
            abort: AtomicBool::new(false),
            graceful: AtomicBool::new(false),
            retract: Arc::new(AtomicBool::new(false)),
            started: AtomicBool::new(false),
            recheck_asked: AtomicBool::new(false),
            reconciled_at_ms: AtomicU64::new(0),
            reconcile_tried_ms: AtomicU64::new(0),
            seq: AtomicU64::new(0),
        }
    }

    pub fn aborting(&self) -> bool {
        self.abort.load(Ordering::SeqCst)
    }

    pub fn status(&self) -> AgentStatus {
        let (queue_len, outbox_len) = {
            let s = lock(&self.state);
            (s.queue_len(), s.outbox_len())
        };
        let b = lock(&self.bundles);
        let state = match (lock(&self.fault).clone(), lock(&self.in_flight).clone()) {
            (Some(f), _) => CellState::Faulted {
                fault: f.fault,
                since_ms: Some(f.since_ms),
                task: Some(f.task),
                next_step: Some(FAULT_NEXT_STEP.into()),
            },
            (None, Some(task)) => CellState::Busy { task },
            (None, None) => CellState::Idle,
        };
        AgentStatus {
            proto: PROTO_VERSION,
            plant: self.cfg.plant.clone(),
            cell: self.cfg.cell.clone(),
            tool_type: self.cfg.tool_type.clone(),
            sites: self.cfg.sites.clone(),
            state,
            queue_len,
            queue_capacity: self.cfg.queue_capacity,
            outbox_len,
            bundle: b.current.as_ref().map(|(v, _)| BundleRef {
                tool_type: v.manifest.tool_type.clone(),
                version: v.manifest.version,
                payload_sha256: v.manifest.payload_sha256.clone(),
            }),
            bundle_refusal: b.refusal.clone(),
            seq: self.seq.fetch_add(1, Ordering::Relaxed),
            at_ms: now_ms(),
        }
    }
}
