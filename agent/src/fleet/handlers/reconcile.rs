//! Reconciliation: the coordinator is told which attempts are queued here and names those it took back
//! (re-dispatched while we were away, or expired unanswered); those are cancelled. It runs at the start,
//! before the worker may run anything, on every reconnect ([`on_reconnect`]: the coordinator answers again
//! after a silence, or the session regains a link), and before the worker starts each offer ([`recheck`]), so
//! that a round's cancellation or a re-dispatch reaches the queue before the arm moves. When the
//! coordinator does not answer in time a fresh offer runs autonomously; one older than
//! `offer_recheck` waits until the coordinator answers.

use std::sync::atomic::Ordering;

use swab_common::bundle::BundlePayload;
use swab_common::proto::{self, CoordEndpoint, ReconcileReply, ReconcileRequest, PROTO_VERSION};

use crate::fleet::error::FleetError;
use crate::fleet::link::Link;
use crate::fleet::now_ms;
use crate::fleet::shared::lock;

/// Reconciles, then lets the worker start. A cancel that cannot be persisted stops the start: running
/// that attempt anyway would swab a task the coordinator already gave to another cell.
pub(crate) async fn at_start<P: BundlePayload>(link: &Link<P>) -> Result<(), FleetError> {
    reconcile(link, "start").await?;
    link.shared.started.store(true, Ordering::SeqCst);
    link.shared.wake.notify_all();
    Ok(())
}

/// The worker's next offer is about to start: confirm the queue with the coordinator. A failure is logged; the
/// worker asks again while the offer stays stale and unconfirmed.
pub(crate) async fn recheck<P: BundlePayload>(link: &Link<P>) {
    if let Err(e) = reconcile(link, "recheck of a stale offer").await {
        let cfg = &link.shared.cfg;
        tracing::warn!(plant = %cfg.plant, cell = %cfg.cell, "reconcile before a stale offer failed: {e}");
    }
}

/// The coordinator answers again, or the session regained a link: whatever it took back meanwhile leaves the
/// queue now (not only when the worker reaches it), so the status and the queue tell the truth at once.
pub(crate) async fn on_reconnect<P: BundlePayload>(link: &mut Link<P>) {
    let shared = link.shared.clone();
    let (plant, cell) = (&shared.cfg.plant, &shared.cfg.cell);
    tracing::info!(plant = %plant, cell = %cell, "reconnected: reconciling the queue with the coordinator");
    match reconcile(link, "reconnect").await {
        Ok(answered) => {
            // A dropped entry changes the status; the worker may be waiting on a confirmation.
            link.publish_status |= answered;
            shared.wake.notify_all();
        }
        Err(e) => tracing::warn!(plant = %plant, cell = %cell, "reconcile after a reconnect failed: {e}"),
    }
}

/// One reconcile; returns whether the coordinator answered. Cancels are persisted before the answer is
/// recorded as the latest confirmation.
async fn reconcile<P: BundlePayload>(link: &Link<P>, why: &str) -> Result<bool, FleetError> {
    let shared = &link.shared;
    let (plant, cell) = (&shared.cfg.plant, &shared.cfg.cell);
    let queued = lock(&shared.state).queued_keys();
    let asked_at = now_ms();
    let req = ReconcileRequest { proto: PROTO_VERSION, plant: plant.clone(), cell: cell.clone(), queued };
    let reply = link
        .get_first(
            &proto::coord_key(CoordEndpoint::Reconcile),
            Some(proto::encode(&req)),
            shared.cfg.reconcile_timeout,
        )
        .await;
    shared.reconcile_tried_ms.store(asked_at, Ordering::SeqCst);
    match reply.map(|b| proto::decode::<ReconcileReply>(&b)) {
        Some(Ok(r)) => {
            {
                let mut s = lock(&shared.state);
                for key in r.cancel {
                    if s.cancel(&key)? {
                        tracing::info!(
                            plant = %plant, cell = %cell, key = %key,
                            "queued attempt dropped ({why}): the coordinator took it back"
                        );
                    }
                }
            }
            shared.reconciled_at_ms.store(asked_at, Ordering::SeqCst);
            Ok(true)
        }
        Some(Err(e)) => {
            tracing::warn!(plant = %plant, cell = %cell, "malformed reconcile reply ({why}): {e}");
            Ok(false)
        }
        None => {
            tracing::debug!(plant = %plant, cell = %cell, "no reconcile reply ({why})");
            Ok(false)
        }
    }
}
