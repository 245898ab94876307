//! Dispatch: every pending task is offered to the least-loaded capable live cell; refusals try the next
//! cell, unanswered offers are re-sent with the same idempotency key while the cell stays live, and
//! expire after `offer_expiry`. A task no live cell can take (none serves it, or every one refused it for
//! a lasting reason) becomes `unassignable` with the reason and is offered again only when the fleet
//! changes. Every offer carries a deadline, the end of its answer window.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::time::Duration;

use swab_common::proto::{
    self, AssignDecision, AssignReply, AssignRequest, Channel, Refusal, TaskAssignment, PROTO_VERSION,
};
use tokio::sync::watch;

use crate::core::{lock, now_ms, Core};
use crate::CoordError;

/// Offers one assignment to its cell, sealed, with a deadline (the end of the answer window: the cell
/// refuses an offer that reaches it later); `None` when no reply came in time. Only a reply sealed by the
/// cell's enrolled key for this very query, about this attempt, counts ([`Core::query_cell`]).
async fn offer(
    core: &Core,
    session: &zenoh::Session,
    task: &TaskAssignment,
    timeout: Duration,
) -> Option<AssignReply> {
    let mut task = task.clone();
    task.offer_deadline_ms = Some(now_ms() + timeout.as_millis() as u64);
    let req = proto::encode(&AssignRequest { proto: PROTO_VERSION, task: task.clone() });
    let (plant, cell) = (&task.plant, &task.cell);
    match core.query_cell::<AssignReply>(session, plant, cell, Channel::Assign, req, timeout).await {
        Ok(Some(reply)) if reply.idempotency_key == task.idempotency_key => Some(reply),
        Ok(Some(reply)) => {
            tracing::warn!(
                plant = %plant, cell = %cell, task = %task.idempotency_key,
                "reply about {} to the offer of {} ignored", reply.idempotency_key, task.idempotency_key
            );
            None
        }
        Ok(None) => None,
        Err(e) => {
            tracing::debug!(plant = %plant, cell = %cell, task = %task.idempotency_key, "offer not sent: {e}");
            None
        }
    }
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
    forget_revoked(core)?;
    let uncertain = std::mem::take(&mut *lock(&core.uncertain));
    for (n, task) in uncertain.iter().enumerate() {
        if stopping() {
            // Not re-sent: kept for the record, as they were.
            lock(&core.uncertain).extend(uncertain[n..].iter().cloned());
            return Ok(());
        }
        apply_offer(core, task, offer(core, session, task, core.cfg.offer_timeout).await)?;
    }
    expire_offers(core)?;
    reopen_if_fleet_changed(core)?;
    let pending = lock(&core.store).pending_tasks()?;
    if pending.is_empty() {
        return Ok(());
    }
    let mut load: HashMap<(String, String), usize> =
        lock(&core.store).cells()?.into_iter().map(|c| ((c.plant, c.cell), c.open_attempts)).collect();
    for task in pending {
        let mut candidates = core.capable(&task.plant, &task.site.id, &task.tool_type, None);
        if candidates.is_empty() {
            let why = format!(
                "no live, unfaulted cell of plant {} with tool type {} serves site {}",
                task.plant, task.tool_type, task.site.id
            );
            unassignable(core, &task.task_id, &why)?;
            continue;
        }
        candidates.sort_by_key(|k| (load.get(k).copied().unwrap_or(0), k.clone()));
        let mut refusals = Vec::new();
        let mut placed = false;
        // Every offer consumes an attempt number, so a refusal's key is never reused for another cell.
        for (attempt, cell) in (task.next_attempt..).zip(candidates) {
            if stopping() {
                return Ok(());
            }
            let mut t = task.clone();
            t.next_attempt = attempt;
            let assignment = t.assignment(&cell.1);
            lock(&core.store).record_offer(&assignment, now_ms())?;
            let reply = offer(core, session, &assignment, core.cfg.offer_timeout).await;
            if let Some(AssignDecision::Refused(why)) = reply.as_ref().map(|r| &r.decision) {
                refusals.push((cell.1.clone(), why.clone()));
            }
            let accepted =
                matches!(reply.as_ref().map(|r| &r.decision), Some(AssignDecision::Accepted { .. }) | None);
            apply_offer(core, &assignment, reply)?;
            if accepted {
                *load.entry(cell).or_default() += 1;
                placed = true;
                break;
            }
        }
        // Every capable cell refused for a reason that lasts until the fleet changes (a full queue or an
        // offer that arrived late does not: that task is offered again at the next pass).
        let transient = |r: &Refusal| matches!(r, Refusal::Busy { .. } | Refusal::Expired { .. });
        if !placed && !refusals.iter().any(|(_, r)| transient(r)) {
            let why = refusals.iter().map(|(c, r)| format!("{c}: {r:?}")).collect::<Vec<_>>().join("; ");
            unassignable(core, &task.task_id, &format!("every capable cell refused it ({why})"))?;
        }
    }
    Ok(())
}

/// How often at most the unassignable tasks are offered again when the fleet keeps changing.
const REOPEN_MIN_INTERVAL_MS: u64 = 1000;

fn unassignable(core: &Core, task_id: &str, why: &str) -> Result<(), CoordError> {
    if lock(&core.store).mark_unassignable(task_id, why, now_ms())? {
        tracing::warn!(task = %task_id, "task unassignable, offered again when the fleet changes: {why}");
    }
    Ok(())
}

/// Offers never answered within `offer_expiry` are closed and their tasks offered again; the cell, when
/// it reconciles, drops an expired attempt it may have queued.
fn expire_offers(core: &Core) -> Result<(), CoordError> {
    let before = now_ms().saturating_sub(core.cfg.offer_expiry.as_millis() as u64);
    let expired = lock(&core.store).expire_offers(before)?;
    if !expired.is_empty() {
        lock(&core.uncertain).retain(|t| !expired.contains(&t.idempotency_key));
        tracing::warn!(
            "{} offers unanswered for {:?} expired: {expired:?}",
            expired.len(),
            core.cfg.offer_expiry
        );
    }
    Ok(())
}

/// A cell appeared or changed what it can take: the unassignable tasks are pending again (at most once
/// per [`REOPEN_MIN_INTERVAL_MS`], so a flapping cell cannot turn into an offer storm).
fn reopen_if_fleet_changed(core: &Core) -> Result<(), CoordError> {
    let now = now_ms();
    if !core.fleet_changed.load(Ordering::SeqCst)
        || now < core.last_reopen_ms.load(Ordering::SeqCst) + REOPEN_MIN_INTERVAL_MS
    {
        return Ok(());
    }
    core.fleet_changed.store(false, Ordering::SeqCst);
    core.last_reopen_ms.store(now, Ordering::SeqCst);
    let n = lock(&core.store).reopen_unassignable(now)?;
    if n > 0 {
        tracing::info!("the fleet changed: {n} unassignable tasks offered again");
    }
    Ok(())
}

/// A cell revoked while it runs (`swab-coordinator cells revoke`, another process on the store) is offered
/// nothing more: it leaves the live set and its unanswered offers are dropped.
fn forget_revoked(core: &Core) -> Result<(), CoordError> {
    let enrolled: std::collections::HashSet<(String, String)> =
        lock(&core.store).enrolments()?.into_iter().map(|e| (e.plant, e.cell)).collect();
    let mut live = lock(&core.live);
    for (plant, cell) in live.iter().filter(|k| !enrolled.contains(*k)) {
        tracing::warn!(plant, cell, "{plant}/{cell} is no longer enrolled: it is offered no more work");
    }
    live.retain(|k| enrolled.contains(k));
    drop(live);
    lock(&core.statuses).retain(|k, _| enrolled.contains(k));
    lock(&core.uncertain).retain(|t| enrolled.contains(&(t.plant.clone(), t.cell.clone())));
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
