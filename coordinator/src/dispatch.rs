//! Dispatch: every pending task is offered to the least-loaded capable live cell; refusals try the next
//! cell, unanswered offers are re-sent with the same idempotency key while the cell stays live.

use std::collections::HashMap;
use std::time::Duration;

use swab_common::proto::{
    self, AssignDecision, AssignReply, AssignRequest, Channel, TaskAssignment, PROTO_VERSION,
};
use tokio::sync::watch;
use zenoh::bytes::Encoding;

use crate::core::{lock, now_ms, Core};
use crate::CoordError;

/// Offers one assignment to its cell; `None` when no reply came in time.
async fn offer(session: &zenoh::Session, task: &TaskAssignment, timeout: Duration) -> Option<AssignReply> {
    let req = AssignRequest { proto: PROTO_VERSION, task: task.clone() };
    let key = proto::cell_key(&task.plant, &task.cell, Channel::Assign);
    let replies = session
        .get(key)
        .payload(proto::encode(&req))
        .encoding(Encoding::APPLICATION_JSON)
        .timeout(timeout)
        .await
        .ok()?;
    while let Ok(r) = replies.recv_async().await {
        if let Ok(sample) = r.result() {
            return proto::decode::<AssignReply>(&sample.payload().to_bytes()).ok();
        }
    }
    None
}

/// One dispatch pass: re-send uncertain offers, then offer every pending task to the least-loaded capable
/// live cell, trying the next one on refusal.
/// A stop asked on `shutdown` ends the pass before its next offer.
pub(crate) async fn dispatch_pass(
    core: &Core,
    session: &zenoh::Session,
    shutdown: &watch::Receiver<bool>,
) -> Result<(), CoordError> {
    let stopping = || *shutdown.borrow();
    let uncertain = std::mem::take(&mut *lock(&core.uncertain));
    for (n, task) in uncertain.iter().enumerate() {
        if stopping() {
            // Not re-sent: kept for the record, as they were.
            lock(&core.uncertain).extend(uncertain[n..].iter().cloned());
            return Ok(());
        }
        apply_offer(core, task, offer(session, task, core.cfg.offer_timeout).await)?;
    }
    let pending = lock(&core.store).pending_tasks()?;
    if pending.is_empty() {
        return Ok(());
    }
    let mut load: HashMap<(String, String), usize> =
        lock(&core.store).cells()?.into_iter().map(|c| ((c.plant, c.cell), c.open_attempts)).collect();
    for task in pending {
        let mut candidates = core.capable(&task.plant, &task.site.id, &task.tool_type, None);
        candidates.sort_by_key(|k| (load.get(k).copied().unwrap_or(0), k.clone()));
        // Every offer consumes an attempt number, so a refusal's key is never reused for another cell.
        for (attempt, cell) in (task.next_attempt..).zip(candidates) {
            if stopping() {
                return Ok(());
            }
            let mut t = task.clone();
            t.next_attempt = attempt;
            let assignment = t.assignment(&cell.1);
            lock(&core.store).record_offer(&assignment, now_ms())?;
            let reply = offer(session, &assignment, core.cfg.offer_timeout).await;
            let accepted =
                matches!(reply.as_ref().map(|r| &r.decision), Some(AssignDecision::Accepted { .. }) | None);
            apply_offer(core, &assignment, reply)?;
            if accepted {
                *load.entry(cell).or_default() += 1;
                break;
            }
        }
    }
    Ok(())
}

fn apply_offer(core: &Core, task: &TaskAssignment, reply: Option<AssignReply>) -> Result<(), CoordError> {
    let mut store = lock(&core.store);
    match reply.map(|r| r.decision) {
        Some(AssignDecision::Accepted { .. }) => store.record_accepted(&task.idempotency_key)?,
        Some(AssignDecision::Refused(why)) => {
            tracing::info!("{}/{} refused {}: {why:?}", task.plant, task.cell, task.idempotency_key);
            store.record_refused(&task.idempotency_key, &why)?
        }
        None => {
            if core.is_live(&task.plant, &task.cell) {
                lock(&core.uncertain).push(task.clone());
            }
        }
    }
    Ok(())
}
