//! The executor's live feed ([`Live`]): decimated telemetry handed from the worker thread to the link's
//! publisher without ever blocking the swab.

use std::sync::atomic::{AtomicU64, Ordering};

use swab_common::proto::TelemetrySample;
use tokio::sync::mpsc;

/// The executor's live feed: decimated telemetry for live views, published on the cell's telemetry key.
/// Never blocks the caller: when the publisher lags, samples are dropped (and counted).
pub struct Live {
    tx: Option<mpsc::Sender<TelemetrySample>>,
    dropped: AtomicU64,
}

impl Live {
    /// A feed that goes nowhere (tests, tools).
    pub fn none() -> Self {
        Self { tx: None, dropped: AtomicU64::new(0) }
    }

    /// A feed into the link's telemetry publisher.
    pub(super) fn to(tx: mpsc::Sender<TelemetrySample>) -> Self {
        Self { tx: Some(tx), dropped: AtomicU64::new(0) }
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
