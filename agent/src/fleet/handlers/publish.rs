//! The link's own output: the worker's news (status changed, a result ready, learning statistics), the
//! swab's telemetry, and the periodic resend of unacknowledged results.

use swab_common::bundle::BundlePayload;
use swab_common::proto::{self, TelemetrySample};

use crate::fleet::link::Link;
use crate::fleet::shared::lock;
use crate::fleet::worker::WorkerEvent;

pub(crate) async fn worker_event<P: BundlePayload>(link: &mut Link<P>, event: WorkerEvent) {
    match event {
        WorkerEvent::StatusChanged => link.publish_status = true,
        WorkerEvent::ResultReady => link.flush_outbox = true,
        WorkerEvent::Learning(stats) => link.put(&link.keys.learning, proto::encode(&stats)).await,
        WorkerEvent::Recheck => {
            super::reconcile::recheck(link).await;
            link.shared.recheck_asked.store(false, std::sync::atomic::Ordering::SeqCst);
            link.shared.wake.notify_all();
        }
    }
}

pub(crate) async fn telemetry<P: BundlePayload>(link: &Link<P>, sample: &TelemetrySample) {
    link.put(&link.keys.telemetry, proto::encode(sample)).await
}

/// Results are resent until acknowledged.
pub(crate) fn outbox_tick<P: BundlePayload>(link: &mut Link<P>) {
    link.flush_outbox = lock(&link.shared.state).outbox_len() > 0;
}
