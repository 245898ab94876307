//! The coordinator's shared state ([`Core`]): the store, the last status and liveliness of each cell,
//! offers awaiting an answer, and the questions every handler asks of them.

use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::{SystemTime, UNIX_EPOCH};

use swab_common::bundle::SignedBundle;
use swab_common::proto::{
    self, AgentStatus, BundleAnnouncement, BundleListing, CellId, CellState, LearningStats, TaskAssignment,
    PROTO_VERSION,
};
use tokio::sync::Notify;
use zenoh::bytes::Encoding;

use crate::auth::Auth;
use crate::{learning, CoordError, CoordinatorConfig, Store};

pub(crate) fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// Locks a mutex; a holder that panicked leaves plain data, still usable.
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// One event of the dashboard's live stream: its kind (`status`, `result`, `telemetry`) and JSON body.
#[derive(Debug, Clone)]
pub(crate) struct LiveEvent {
    pub kind: &'static str,
    pub data: std::sync::Arc<str>,
}

/// Events the live stream holds for a slow client before that client is dropped.
pub(crate) const LIVE_BACKLOG: usize = 4096;

pub(crate) struct Core {
    pub(crate) store: Mutex<Store>,
    /// Last status per live cell: capabilities (tool type, sites) and queue.
    pub(crate) statuses: Mutex<HashMap<(String, String), AgentStatus>>,
    pub(crate) live: Mutex<HashSet<(String, String)>>,
    /// Offers that got no reply: re-sent with the same idempotency key while the cell stays live.
    pub(crate) uncertain: Mutex<Vec<TaskAssignment>>,
    pub(crate) cfg: CoordinatorConfig,
    pub(crate) kick: Notify,
    /// Seals what the coordinator says; checks what the cells say.
    pub(crate) auth: Auth,
    /// A cell appeared or its capabilities changed (tool type, sites, bundle, faulted or not): the
    /// unassignable tasks are offered again at the next dispatch pass.
    pub(crate) fleet_changed: AtomicBool,
    /// When the unassignable tasks were last offered again (unix ms).
    pub(crate) last_reopen_ms: AtomicU64,
    /// Per-peer budgets on the API.
    pub(crate) limiter: crate::ratelimit::Limiter,
    /// The dashboard's live stream (statuses, results, telemetry); nothing is kept without a listener.
    pub(crate) live_feed: tokio::sync::broadcast::Sender<LiveEvent>,
}

impl Core {
    pub(crate) fn new(store: Store, cfg: CoordinatorConfig, auth: Auth) -> Self {
        Core {
            limiter: crate::ratelimit::Limiter::new(cfg.api_rate),
            auth,
            store: Mutex::new(store),
            statuses: Mutex::new(HashMap::new()),
            live: Mutex::new(HashSet::new()),
            uncertain: Mutex::new(Vec::new()),
            cfg,
            kick: Notify::new(),
            fleet_changed: AtomicBool::new(false),
            last_reopen_ms: AtomicU64::new(0),
            live_feed: tokio::sync::broadcast::channel(LIVE_BACKLOG).0,
        }
    }

    /// Hands `body` to the dashboard's live stream as a `kind` event; never waits (a client that falls
    /// behind loses its place and is dropped by its stream).
    pub(crate) fn publish_live<T: serde::Serialize>(&self, kind: &'static str, body: &T) {
        if self.live_feed.receiver_count() == 0 {
            return;
        }
        if let Ok(json) = serde_json::to_string(body) {
            let _ = self.live_feed.send(LiveEvent { kind, data: json.into() });
        }
    }

    pub(crate) fn is_live(&self, plant: &str, cell: &str) -> bool {
        lock(&self.live).contains(&(plant.to_string(), cell.to_string()))
    }

    /// Live, unfaulted cells of `plant` with `tool` that serve `site` (but not `exclude`).
    pub(crate) fn capable(
        &self,
        plant: &str,
        site: &str,
        tool: &str,
        exclude: Option<&(String, String)>,
    ) -> Vec<(String, String)> {
        let live = lock(&self.live).clone();
        lock(&self.statuses)
            .iter()
            .filter(|(k, s)| {
                live.contains(*k)
                    && Some(*k) != exclude
                    && k.0 == plant
                    && s.tool_type == tool
                    && s.sites.iter().any(|x| x == site)
                    && !matches!(s.state, CellState::Faulted { .. })
            })
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// Live, unfaulted cells of a tool type, least loaded first: where a canary may run.
    fn canary_candidates(&self, tool: &str) -> Result<Vec<CellId>, CoordError> {
        let live = lock(&self.live).clone();
        let statuses = lock(&self.statuses).clone();
        let mut cells: Vec<(usize, CellId)> = lock(&self.store)
            .cells()?
            .into_iter()
            .filter(|c| {
                let k = (c.plant.clone(), c.cell.clone());
                live.contains(&k)
                    && statuses
                        .get(&k)
                        .is_some_and(|s| s.tool_type == tool && !matches!(s.state, CellState::Faulted { .. }))
            })
            .map(|c| (c.open_attempts, CellId { plant: c.plant, cell: c.cell }))
            .collect();
        cells.sort_by(|a, b| (a.0, &a.1.plant, &a.1.cell).cmp(&(b.0, &b.1.plant, &b.1.cell)));
        Ok(cells.into_iter().map(|(_, c)| c).collect())
    }

    /// One swab's learning statistics: merge, then refit and start a canary when due.
    pub(crate) fn on_learning(&self, stats: LearningStats) -> Result<Option<BundleAnnouncement>, CoordError> {
        let cfg = &self.cfg.learning;
        if !learning::ingest(&mut lock(&self.store), cfg, &stats, now_ms())? {
            return Ok(None);
        }
        let key = self.cfg.signing_key.as_ref();
        // Most ingests find no refit due: they are answered without listing the fleet's cells.
        match learning::refit_pending(&mut lock(&self.store), cfg, key, &stats.tool_type) {
            Ok(Some(why)) => {
                tracing::debug!(
                    plant = %stats.plant, cell = %stats.cell, task = %stats.task.task_id,
                    "fleet refit of {}: {why}", stats.tool_type
                );
                return Ok(None);
            }
            Ok(None) => {}
            Err(e) => {
                tracing::warn!(
                    plant = %stats.plant, cell = %stats.cell, task = %stats.task.task_id,
                    "fleet refit of {} not checked: {e}", stats.tool_type
                );
                return Ok(None);
            }
        }
        let candidates = self.canary_candidates(&stats.tool_type)?;
        // The statistics are merged by now: a failed refit is the coordinator's problem, not the cell's.
        let outcome = match learning::maybe_refit(
            &mut lock(&self.store),
            cfg,
            key,
            &stats.tool_type,
            &candidates,
            now_ms(),
        ) {
            Ok(o) => o,
            Err(e) => {
                tracing::warn!("fleet refit of {} failed: {e}", stats.tool_type);
                return Ok(None);
            }
        };
        match outcome {
            learning::RefitOutcome::Canary(a, _) => Ok(Some(a)),
            learning::RefitOutcome::TwinRefused(why, regions) => {
                tracing::warn!(
                    "fleet refit of {} refused by the closed-loop twin, nothing signed: {why}; regions {regions:?}",
                    stats.tool_type
                );
                Ok(None)
            }
            learning::RefitOutcome::NoImprovement(regions) => {
                tracing::info!("fleet refit of {} improved no region: {regions:?}", stats.tool_type);
                Ok(None)
            }
            learning::RefitOutcome::Waiting(why) => {
                tracing::debug!("fleet refit of {}: {why}", stats.tool_type);
                Ok(None)
            }
        }
    }

    /// A cell's liveliness vanished: its unstarted attempts go to another capable live cell, if any.
    pub(crate) fn cell_lost(&self, plant: &str, cell: &str) -> Result<usize, CoordError> {
        let me = (plant.to_string(), cell.to_string());
        let mut store = lock(&self.store);
        store.set_live(plant, cell, false)?;
        let mut moved = 0;
        for (key, task_id) in store.unstarted_attempts(plant, cell)? {
            let (p, site, tool) = store.task_target(&task_id)?;
            if !self.capable(&p, &site, &tool, Some(&me)).is_empty() && store.supersede(&key)? {
                moved += 1;
            }
        }
        lock(&self.uncertain).retain(|t| (t.plant.as_str(), t.cell.as_str()) != (plant, cell));
        if moved > 0 {
            self.kick.notify_one();
        }
        Ok(moved)
    }

    pub(crate) fn on_status(&self, status: AgentStatus) -> Result<(), CoordError> {
        let store = lock(&self.store);
        store.set_status(&status)?;
        if let CellState::Busy { task } = &status.state {
            store.record_started(&status.plant, &status.cell, &task.task_id, task.attempt)?;
        }
        drop(store);
        let key = (status.plant.clone(), status.cell.clone());
        let before = lock(&self.statuses).insert(key, status.clone());
        if before.is_none_or(|b| capabilities_differ(&b, &status)) {
            self.fleet_changed();
        }
        Ok(())
    }

    /// Something a task's assignability depends on changed: wake the dispatcher to offer again.
    pub(crate) fn fleet_changed(&self) {
        self.fleet_changed.store(true, Ordering::SeqCst);
        self.kick.notify_one();
    }

    /// The announcement of a tool type's current bundle (None: it has none).
    pub(crate) fn announcement(&self, tool_type: &str) -> Result<Option<BundleAnnouncement>, CoordError> {
        Ok(lock(&self.store).current_bundle(tool_type)?.map(|b| BundleAnnouncement {
            proto: PROTO_VERSION,
            tool_type: tool_type.into(),
            version: b.listing.version,
            payload_sha256: b.listing.payload_sha256,
            canary: None,
        }))
    }

    /// Announces the current bundle of `tool_type`, if it has one; a failure is logged.
    pub(crate) async fn announce_current(&self, session: &zenoh::Session, tool_type: &str) {
        match self.announcement(tool_type) {
            Ok(Some(a)) => announce(self, session, &a).await,
            Ok(None) => {}
            Err(e) => tracing::warn!("bundle announcement of {tool_type} not sent: {e}"),
        }
    }

    /// Queries a cell's `channel` with `request`, sealed, and returns the first reply sealed by that cell's
    /// enrolled key for this very query that decodes; replies that fail are logged and ignored (so an
    /// impostor answering on the cell's key changes nothing). `Ok(None)`: no such reply in `timeout`.
    pub(crate) async fn query_cell<M: proto::WireMessage>(
        &self,
        session: &zenoh::Session,
        plant: &str,
        cell: &str,
        channel: proto::Channel,
        request: Vec<u8>,
        timeout: std::time::Duration,
    ) -> Result<Option<M>, CoordError> {
        let key = proto::cell_key(plant, cell, channel);
        let (seal, request_seq) = self.auth.seal(proto::SealContext::Query(&key), &request);
        let replies = session
            .get(&key)
            .payload(request)
            .encoding(Encoding::APPLICATION_JSON)
            .attachment(seal)
            .timeout(timeout)
            .await
            .map_err(CoordError::zenoh(format!("querying {key}")))?;
        while let Ok(r) = replies.recv_async().await {
            let Ok(sample) = r.result() else { continue };
            let payload = sample.payload().to_bytes();
            let context = proto::SealContext::Reply { key: &key, request_seq };
            let checked = proto::decode::<M>(&payload).map_err(CoordError::from).and_then(|m| {
                self.auth.check_cell_seal(
                    &self.store,
                    plant,
                    cell,
                    context,
                    sample.attachment(),
                    &payload,
                )?;
                Ok(m)
            });
            match checked {
                Ok(m) => return Ok(Some(m)),
                Err(e) => tracing::warn!(plant, cell, "reply on {key} ignored: {e}"),
            }
        }
        Ok(None)
    }

    /// Puts `bytes` on `key` sealed by the coordinator; a failed put is logged (its owner retries).
    pub(crate) async fn put_sealed(&self, session: &zenoh::Session, key: &str, bytes: Vec<u8>) {
        let (seal, _) = self.auth.seal(proto::SealContext::Put(key), &bytes);
        if let Err(e) = session.put(key, bytes).encoding(Encoding::APPLICATION_JSON).attachment(seal).await {
            tracing::warn!("put on {key} failed: {e}");
        }
    }
}

/// Whether two statuses of a cell differ in what decides which tasks it can take.
fn capabilities_differ(a: &AgentStatus, b: &AgentStatus) -> bool {
    let faulted = |s: &AgentStatus| matches!(s.state, CellState::Faulted { .. });
    let bundle = |s: &AgentStatus| s.bundle.as_ref().map(|b| (b.version, b.payload_sha256.clone()));
    a.tool_type != b.tool_type || a.sites != b.sites || faulted(a) != faulted(b) || bundle(a) != bundle(b)
}

/// Puts a bundle announcement; a failure is logged (agents also ask at start).
pub(crate) async fn announce(core: &Core, session: &zenoh::Session, a: &BundleAnnouncement) {
    let key = proto::bundle_announce_key(&a.tool_type);
    tracing::info!(tool_type = %a.tool_type, version = a.version, canary = ?a.canary, "bundle announced");
    core.put_sealed(session, &key, proto::encode(a)).await;
}

/// The store's listing of a signed bundle (not current until promoted).
pub(crate) fn listing(b: &SignedBundle) -> BundleListing {
    BundleListing {
        tool_type: b.manifest.tool_type.clone(),
        version: b.manifest.version,
        payload_sha256: b.manifest.payload_sha256.clone(),
        current: false,
        created_unix_s: b.manifest.created_unix_s,
        expires_unix_s: b.manifest.expires_unix_s,
    }
}
