//! What the cells publish, one handler per kind: liveliness, status, results (acknowledged after the
//! commit), learning statistics, bundle queries. Each handler contains its own errors: a store error on
//! one event is logged with the cell and task it concerns, and the coordinator goes on with the next.

use swab_common::proto::{
    self, AgentStatus, BundleQuery, CellState, Channel, LearningStats, ResultAck, ResultReport, PROTO_VERSION,
};
use zenoh::bytes::Encoding;
use zenoh::sample::{Sample, SampleKind};

use crate::api::reply;
use crate::core::{announce, lock, now_ms, Core};
use crate::{learning, CoordError};

/// A cell's liveliness token appeared or vanished.
pub(crate) fn on_alive(core: &Core, sample: &Sample) {
    let Ok((plant, cell, _)) = proto::parse_cell_key(sample.key_expr().as_str()) else { return };
    match sample.kind() {
        SampleKind::Put => {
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
    let status = match proto::decode::<AgentStatus>(&sample.payload().to_bytes()) {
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
    if let Err(e) = core.on_status(status) {
        tracing::warn!("status of {plant}/{cell} ({task}) not stored: {e}");
    }
}

/// A swab's result: committed, then acknowledged; a new one may decide a running canary.
pub(crate) async fn on_result(core: &Core, session: &zenoh::Session, sample: &Sample) {
    let report: ResultReport = match proto::decode(&sample.payload().to_bytes()) {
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
    if let Err(e) = session.put(key, proto::encode(&ack)).encoding(Encoding::APPLICATION_JSON).await {
        tracing::debug!("ack put failed: {e}");
    }
    if !newly_stored {
        return;
    }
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
                announce(session, &a).await;
            }
        }
        Ok(None) => {}
        Err(e) => tracing::warn!("rollout decision failed: {e}"),
    }
}

/// One swab's learning statistics.
pub(crate) async fn on_learning(core: &Core, session: &zenoh::Session, sample: &Sample) {
    match proto::decode::<LearningStats>(&sample.payload().to_bytes()) {
        Ok(stats) => match core.on_learning(stats) {
            Ok(Some(a)) => announce(session, &a).await,
            Ok(None) => {}
            Err(e) => tracing::warn!("learning statistics on {} refused: {e}", sample.key_expr()),
        },
        Err(e) => tracing::warn!("learning statistics on {} refused: {e}", sample.key_expr()),
    }
}

/// `swab/_bundles/<tool>/current`: a canary cell gets the canary; everyone else the current bundle.
pub(crate) async fn on_bundle_query(core: &Core, q: &zenoh::query::Query) {
    let tool = q.key_expr().as_str().split('/').nth(2).unwrap_or_default().to_string();
    let asker = q.payload().and_then(|p| proto::decode::<BundleQuery>(&p.to_bytes()).ok());
    match bundle_for(core, &tool, asker.as_ref()) {
        Ok(Some(e)) => reply(q, e).await,
        Ok(None) => {}
        Err(e) => tracing::warn!("bundle lookup of {tool} failed: {e}"),
    }
}

fn bundle_for(core: &Core, tool: &str, asker: Option<&BundleQuery>) -> Result<Option<Vec<u8>>, CoordError> {
    let store = lock(&core.store);
    if let (Some(a), Some(c)) = (asker, store.active_canary(tool)?) {
        if (a.plant.as_str(), a.cell.as_str()) == (c.plant.as_str(), c.cell.as_str()) {
            return Ok(store.bundle_envelope(tool, c.version)?);
        }
    }
    Ok(store.current_bundle(tool)?.map(|b| b.envelope))
}
