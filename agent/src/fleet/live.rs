//! The executor's live feed ([`Live`]): decimated telemetry handed from the worker thread to the link's
//! publisher without ever blocking the swab, and the link's request to retract the swab in flight (a
//! graceful stop whose time ran out).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use swab_common::proto::TelemetrySample;
use tokio::sync::mpsc;

/// The executor's live feed: decimated telemetry for live views, published on the cell's telemetry key.
/// Never blocks the caller: when the publisher lags, samples are dropped (and counted).
pub struct Live {
    tx: Option<mpsc::Sender<TelemetrySample>>,
    dropped: AtomicU64,
    retract: Arc<AtomicBool>,
}

impl Live {
    /// A feed that goes nowhere (tests, tools).
    pub fn none() -> Self {
        Self::with_retract(None, Arc::new(AtomicBool::new(false)))
    }

    /// A feed into the link's telemetry publisher; `retract` is set by the link when the swab in flight
    /// must stop.
    pub(super) fn to(tx: mpsc::Sender<TelemetrySample>, retract: Arc<AtomicBool>) -> Self {
        Self::with_retract(Some(tx), retract)
    }

    /// A feed that goes nowhere, whose retract request is `retract` (executor tests).
    pub fn with_retract(tx: Option<mpsc::Sender<TelemetrySample>>, retract: Arc<AtomicBool>) -> Self {
        Self { tx, dropped: AtomicU64::new(0), retract }
    }

    /// Whether the agent asks the swab in flight to retract and end now (the executor polls this while the
    /// swab runs and hands it to the real-time task as its abort).
    pub fn retract_requested(&self) -> bool {
        self.retract.load(Ordering::SeqCst)
    }

    pub fn telemetry(&self, sample: TelemetrySample) {
        if let Some(tx) = &self.tx {
            if tx.try_send(sample).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Samples dropped because the publisher lagged.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}
