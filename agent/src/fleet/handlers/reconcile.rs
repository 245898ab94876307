//! The start's reconciliation: the coordinator is told which attempts are queued here and names those it
//! re-dispatched while we were away; those are cancelled before the worker may run anything. When the
//! coordinator does not answer in time the agent runs its queue autonomously.

use std::sync::atomic::Ordering;

use swab_common::bundle::BundlePayload;
use swab_common::proto::{self, CoordEndpoint, ReconcileReply, ReconcileRequest, PROTO_VERSION};

use crate::fleet::error::FleetError;
use crate::fleet::link::Link;
use crate::fleet::shared::lock;

/// Reconciles, then lets the worker start. A cancel that cannot be persisted stops the start: running
/// that attempt anyway would swab a task the coordinator already gave to another cell.
pub(crate) async fn at_start<P: BundlePayload>(link: &Link<P>) -> Result<(), FleetError> {
    let shared = &link.shared;
    let (plant, cell) = (&shared.cfg.plant, &shared.cfg.cell);
    let queued = lock(&shared.state).queued_keys();
    let req = ReconcileRequest { proto: PROTO_VERSION, plant: plant.clone(), cell: cell.clone(), queued };
    let reply = link
        .get_first(
            &proto::coord_key(CoordEndpoint::Reconcile),
            Some(proto::encode(&req)),
            shared.cfg.reconcile_timeout,
        )
        .await;
    match reply.map(|b| proto::decode::<ReconcileReply>(&b)) {
        Some(Ok(r)) => {
            let mut s = lock(&shared.state);
            for key in r.cancel {
                s.cancel(&key)?;
            }
        }
        Some(Err(e)) => {
            tracing::warn!("cell {plant}/{cell}: malformed reconcile reply, running the queue as it is: {e}")
        }
        None => tracing::debug!("cell {plant}/{cell}: no reconcile reply, running the queue as it is"),
    }
    shared.started.store(true, Ordering::SeqCst);
    shared.wake.notify_all();
    Ok(())
}
