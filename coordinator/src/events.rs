//! What the cells publish, one handler per kind: liveliness, status, results (acknowledged after the
//! commit), learning statistics, bundle queries. Each handler contains its own errors: a store error on
//! one event is logged with the cell and task it concerns, and the coordinator goes on with the next.
//!
//! Nothing a cell sends is believed unless it is sealed by the key that cell is enrolled with, on that
//! cell's own key, and says nothing about another cell ([`crate::auth`]); a liveliness token (which cannot
//! be sealed) counts only for an enrolled cell, and an offer counts as accepted only on a sealed reply.

use swab_common::proto::{
    self, AgentStatus, BundleQuery, BundleUnchanged, CellState, Channel, LearningStats, ResultAck,
    ResultReport, SealContext, WireMessage, PROTO_VERSION,
};
use zenoh::sample::{Sample, SampleKind};

use crate::api::{reply, reply_sealed};
use crate::auth::same_cell;
use crate::core::{announce, lock, now_ms, Core};
use crate::{learning, CoordError};

/// A message a cell put on its own key `swab/<plant>/<cell>/<channel>`: decoded (within its size limit),
/// sealed by that cell's enrolled key, fresh. Returns the key's plant and cell with the message.
pub(crate) fn from_cell<M: WireMessage>(
    core: &Core,
    sample: &Sample,
) -> Result<(String, String, M), CoordError> {
    let key = sample.key_expr().as_str();
    let (plant, cell, _) = proto::parse_cell_key(key)?;
    let payload = sample.payload().to_bytes();
    let message = proto::decode::<M>(&payload)?;
    core.auth.check_cell_seal(
        &core.store,
        &plant,
        &cell,
        SealContext::Put(key),
        sample.attachment(),
        &payload,
    )?;
    Ok((plant, cell, message))
}

/// Whether `plant/cell` is enrolled; a store error counts as not (and is logged).
fn enrolled(core: &Core, plant: &str, cell: &str) -> bool {
    match lock(&core.store).enrolled_key(plant, cell) {
        Ok(k) => k.is_some(),
        Err(e) => {
            tracing::warn!(plant, cell, "enrolment of {plant}/{cell} not readable: {e}");
            false
        }
    }
}

/// A cell's liveliness token appeared or vanished.
pub(crate) fn on_alive(core: &Core, sample: &Sample) {
    let Ok((plant, cell, _)) = proto::parse_cell_key(sample.key_expr().as_str()) else { return };
    if !enrolled(core, &plant, &cell) {
        if sample.kind() == SampleKind::Put {
            tracing::warn!(
                plant,
                cell,
                "{plant}/{cell} announced itself but is not enrolled: ignored, never listed (enrol its key \
                 with `swab-coordinator cells enroll {plant} {cell} --key CELL.pub`)"
            );
        }
        return;
    }
    match sample.kind() {
        SampleKind::Put => {
            tracing::info!(plant, cell, "{plant}/{cell} connected");
            lock(&core.live).insert((plant.clone(), cell.clone()));
            if let Err(e) = lock(&core.store).set_live(&plant, &cell, true) {
                tracing::warn!("{plant}/{cell} is live, but the store did not record it: {e}");
            }
            tracing::info!(plant = %plant, cell = %cell, "cell connected");
            core.fleet_changed();
        }
        SampleKind::Delete => {
            lock(&core.live).remove(&(plant.clone(), cell.clone()));
            match core.cell_lost(&plant, &cell) {
                Ok(moved) => tracing::info!("{plant}/{cell} left; {moved} unstarted tasks re-dispatched"),
                Err(e) => {
                    tracing::warn!("{plant}/{cell} left; its unstarted tasks were not re-dispatched: {e}")
                }
            }
        }
    }
}

/// After the start-up grace: cells the store knows but whose token never came are handled as lost.
pub(crate) fn on_grace_over(core: &Core) {
    let cells = match lock(&core.store).cells() {
        Ok(c) => c,
        Err(e) => {
            tracing::warn!("cells that left while the coordinator was down not checked: {e}");
            return;
        }
    };
    for c in cells.into_iter().filter(|c| !core.is_live(&c.plant, &c.cell)) {
        if let Err(e) = core.cell_lost(&c.plant, &c.cell) {
            tracing::warn!("{}/{} is gone; its unstarted tasks were not re-dispatched: {e}", c.plant, c.cell);
        }
    }
}

/// A cell's periodic status.
pub(crate) fn on_status(core: &Core, sample: &Sample) {
    let checked = from_cell::<AgentStatus>(core, sample).and_then(|(plant, cell, status)| {
        same_cell("status", (&plant, &cell), (&status.plant, &status.cell))?;
        Ok(status)
    });
    let status = match checked {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!("status on {} refused: {e}", sample.key_expr());
            return;
        }
    };
    let (plant, cell) = (status.plant.clone(), status.cell.clone());
    let task = match &status.state {
        CellState::Busy { task } => format!("task {}#{}", task.task_id, task.attempt),
        _ => "no task".to_string(),
    };
    let live = (core.live_feed.receiver_count() > 0).then(|| status.clone());
    if let Err(e) = core.on_status(status) {
        tracing::warn!("status of {plant}/{cell} ({task}) not stored: {e}");
    } else if let Some(s) = live {
        core.publish_live("status", &s);
    }
}

/// A swab's result: committed, then acknowledged; a new one may decide a running canary.
pub(crate) async fn on_result(core: &Core, session: &zenoh::Session, sample: &Sample) {
    let checked = from_cell::<ResultReport>(core, sample).and_then(|(plant, cell, report)| {
        same_cell("result", (&plant, &cell), (&report.plant, &report.cell))?;
        ran_it(core, &plant, &cell, &report.idempotency_key, "result")?;
        Ok(report)
    });
    let report = match checked {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!("result on {} refused: {e}", sample.key_expr());
            return;
        }
    };
    // Commit first, then acknowledge: an ack always means the result is on disk.
    let stored = lock(&core.store).ingest_result(&report, now_ms());
    let newly_stored = match stored {
        Ok(n) => n,
        Err(e) => {
            tracing::warn!(
                "result {} of {}/{} (task {}) not stored: {e}",
                report.idempotency_key,
                report.plant,
                report.cell,
                report.task_id
            );
            return;
        }
    };
    let ack =
        ResultAck { proto: PROTO_VERSION, idempotency_key: report.idempotency_key.clone(), newly_stored };
    let key = proto::cell_key(&report.plant, &report.cell, Channel::ResultAck);
    core.put_sealed(session, &key, proto::encode(&ack)).await;
    if !newly_stored {
        return;
    }
    core.publish_live("result", &report);
    let cfg = &core.cfg;
    let decided = learning::on_result(
        &mut lock(&core.store),
        &cfg.learning,
        cfg.signing_key.as_ref(),
        &report,
        now_ms(),
    );
    match decided {
        Ok(Some(d)) => {
            let tool = match &d {
                learning::RolloutDecision::Promoted { tool_type, .. }
                | learning::RolloutDecision::RolledBack { tool_type, .. } => tool_type.clone(),
            };
            if let Ok(Some(a)) = core.announcement(&tool) {
                announce(core, session, &a).await;
            }
        }
        Ok(None) => {}
        Err(e) => tracing::warn!("rollout decision failed: {e}"),
    }
}

/// One swab's learning statistics.
pub(crate) async fn on_learning(core: &Core, session: &zenoh::Session, sample: &Sample) {
    let checked = from_cell::<LearningStats>(core, sample).and_then(|(plant, cell, stats)| {
        same_cell("learning statistics", (&plant, &cell), (&stats.plant, &stats.cell))?;
        let key = proto::idempotency_key(&stats.task.task_id, stats.task.attempt);
        ran_it(core, &plant, &cell, &key, "learning statistics")?;
        Ok(stats)
    });
    match checked {
        Ok(stats) => match core.on_learning(stats) {
            Ok(Some(a)) => announce(core, session, &a).await,
            Ok(None) => {}
            Err(e) => tracing::warn!("learning statistics on {} refused: {e}", sample.key_expr()),
        },
        Err(e) => tracing::warn!("learning statistics on {} refused: {e}", sample.key_expr()),
    }
}

/// Refuses a message about attempt `key` from a cell the attempt was not offered to.
fn ran_it(core: &Core, plant: &str, cell: &str, key: &str, what: &str) -> Result<(), CoordError> {
    match lock(&core.store).attempt_cell(key)? {
        Some((p, c)) if (p.as_str(), c.as_str()) == (plant, cell) => Ok(()),
        Some((p, c)) => Err(CoordError::Impersonation(format!(
            "{what} for attempt {key} from {plant}/{cell}, but that attempt was offered to {p}/{c}"
        ))),
        None => {
            Err(CoordError::Impersonation(format!("{what} for attempt {key}, which was never dispatched")))
        }
    }
}

/// `swab/_bundles/<tool>/current`: a canary cell gets the canary; everyone else the current bundle. Only an
/// asker whose query is sealed by its enrolled key is served a canary, or told that the bundle it holds is
/// the one to run ([`BundleUnchanged`], a few bytes in place of the envelope: the polls of an idle fleet).
pub(crate) async fn on_bundle_query(core: &Core, q: &zenoh::query::Query) {
    let key = q.key_expr().as_str().to_string();
    let tool = key.split('/').nth(2).unwrap_or_default().to_string();
    let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let asker = proto::decode::<BundleQuery>(&payload).ok().and_then(|a| {
        core.auth
            .check_cell_seal(
                &core.store,
                &a.plant,
                &a.cell,
                SealContext::Query(&key),
                q.attachment(),
                &payload,
            )
            .map_err(|e| tracing::warn!(plant = %a.plant, cell = %a.cell, "bundle query on {key}: {e}"))
            .ok()
            .map(|seal| (a, seal.seq))
    });
    match bundle_for(core, &tool, asker.as_ref().map(|(a, _)| a)) {
        Ok(Some(bytes)) => match &asker {
            Some((_, request_seq)) => reply_sealed(core, q, *request_seq, bytes).await,
            None => reply(core, q, bytes).await,
        },
        Ok(None) => {}
        Err(e) => tracing::warn!("bundle lookup of {tool} failed: {e}"),
    }
}

/// The reply to a bundle query: the envelope the asker should run, or [`BundleUnchanged`] when it holds it.
fn bundle_for(core: &Core, tool: &str, asker: Option<&BundleQuery>) -> Result<Option<Vec<u8>>, CoordError> {
    let mut store = lock(&core.store);
    let canary = match asker {
        Some(a) => store
            .active_canary(tool)?
            .filter(|c| (a.plant.as_str(), a.cell.as_str()) == (c.plant.as_str(), c.cell.as_str())),
        None => None,
    };
    let version = match canary {
        Some(c) => Some(c.version),
        None => store.current_version(tool)?,
    };
    let Some(served) = version.map(|v| store.served_envelope(tool, v)).transpose()?.flatten() else {
        return Ok(None);
    };
    drop(store);
    let b = served.bundle;
    if asker.is_some_and(|a| a.have.as_ref() == Some(&b)) {
        return Ok(Some(proto::encode(&BundleUnchanged {
            proto: PROTO_VERSION,
            tool_type: b.tool_type,
            version: b.version,
            payload_sha256: b.payload_sha256,
        })));
    }
    Ok(Some(served.envelope.to_vec()))
}
