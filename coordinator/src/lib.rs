//! The fleet coordinator.
//!
//! Layout: [`store`] (SQLite, WAL: the single source of truth), [`run`] (the Zenoh service: liveliness,
//! status, results with ack-after-commit, dispatch with load balancing and re-dispatch, bundle serving and
//! announcement, the `swabctl` API under `swab/_coord/`), [`net`] (loopback/peer session configs).
//! The binaries `swab-coordinator` and `swabctl` only parse arguments and call into this library.

pub mod client;
pub mod demo;
pub mod learning;
pub mod net;
pub mod report;
pub mod settings;
pub mod store;
pub mod tables;

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use ed25519_dalek::{SigningKey, VerifyingKey};
use swab_common::bundle::SignedBundle;
use swab_common::proto::{
    self, AgentStatus, ApiReply, AssignDecision, AssignReply, AssignRequest, BundleAnnouncement,
    BundleCommand, BundleCommandReply, BundleCommandRequest, BundleQuery, CellId, CellState, CellView,
    Channel, CoordEndpoint, DispatchRoundReply, DispatchRoundRequest, FleetStatus, LearningStats,
    ReconcileReply, ReconcileRequest, ResultAck, ResultReport, ResultsQuery, ResultsReply, RetryReply,
    RetryRequest, SiteSelection, TaskAssignment, WireMessage, PROTO_VERSION,
};
use tokio::sync::{watch, Notify};
use zenoh::bytes::Encoding;
use zenoh::sample::SampleKind;

pub use store::{Store, StoreError};

/// Coordinator errors.
#[derive(Debug, thiserror::Error)]
pub enum CoordError {
    #[error("store: {0}")]
    Store(#[from] StoreError),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("{0}")]
    Request(String),
}

fn zerr(e: impl std::fmt::Display) -> CoordError {
    CoordError::Zenoh(e.to_string())
}

/// Timings and keys.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct CoordinatorConfig {
    /// How often pending tasks are offered again.
    pub dispatch_period: Duration,
    pub offer_timeout: Duration,
    /// After start, how long to wait for liveliness tokens before treating absent cells as gone.
    pub liveness_grace: Duration,
    /// Signs re-issued bundles (rollback); without it, rollback is refused.
    pub signing_key: Option<SigningKey>,
    /// When set, published envelopes must carry a valid signature by this key.
    pub publish_key: Option<VerifyingKey>,
    /// Fleet learning and canary rollout (needs `signing_key`).
    pub learning: learning::LearningConfig,
}

impl Default for CoordinatorConfig {
    fn default() -> Self {
        CoordinatorConfig {
            dispatch_period: Duration::from_millis(250),
            offer_timeout: Duration::from_secs(2),
            liveness_grace: Duration::from_secs(2),
            signing_key: None,
            publish_key: None,
            learning: learning::LearningConfig::default(),
        }
    }
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

struct Core {
    store: Mutex<Store>,
    /// Last status per live cell: capabilities (tool type, sites) and queue.
    statuses: Mutex<HashMap<(String, String), AgentStatus>>,
    live: Mutex<HashSet<(String, String)>>,
    /// Offers that got no reply: re-sent with the same idempotency key while the cell stays live.
    uncertain: Mutex<Vec<TaskAssignment>>,
    cfg: CoordinatorConfig,
    kick: Notify,
}

impl Core {
    fn capable(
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
    fn on_learning(&self, stats: LearningStats) -> Result<Option<BundleAnnouncement>, CoordError> {
        let cfg = &self.cfg.learning;
        if !learning::ingest(&mut lock(&self.store), cfg, &stats, now_ms())? {
            return Ok(None);
        }
        let candidates = self.canary_candidates(&stats.tool_type)?;
        // The statistics are merged by now: a failed refit is the coordinator's problem, not the cell's.
        let outcome = match learning::maybe_refit(
            &mut lock(&self.store),
            cfg,
            self.cfg.signing_key.as_ref(),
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
    fn cell_lost(&self, plant: &str, cell: &str) -> Result<usize, CoordError> {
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

    fn on_status(&self, status: AgentStatus) -> Result<(), CoordError> {
        let store = lock(&self.store);
        store.set_status(&status)?;
        if let CellState::Busy { task } = &status.state {
            store.record_started(&status.plant, &status.cell, &task.task_id, task.attempt)?;
        }
        drop(store);
        let first =
            lock(&self.statuses).insert((status.plant.clone(), status.cell.clone()), status).is_none();
        if first {
            self.kick.notify_one();
        }
        Ok(())
    }

    fn dispatch_round(&self, req: DispatchRoundRequest) -> Result<DispatchRoundReply, CoordError> {
        let mut store = lock(&self.store);
        let round_id = req.round_id.clone().unwrap_or_else(|| format!("r{}", now_ms()));
        let mut sites = Vec::new();
        for p in &req.plants {
            let chosen = match &p.selection {
                SiteSelection::Sites { sites } => {
                    for s in sites {
                        store.upsert_site(&p.plant, s)?;
                    }
                    sites.clone()
                }
                SiteSelection::Zone { zone } => store.sites(&p.plant, Some(*zone))?,
                SiteSelection::All => store.sites(&p.plant, None)?,
            };
            if chosen.is_empty() {
                return Err(CoordError::Request(format!(
                    "plant {} has no site matching {:?}",
                    p.plant, p.selection
                )));
            }
            sites.extend(chosen.into_iter().map(|s| (p.plant.clone(), s)));
        }
        let request_json = serde_json::to_string(&req).unwrap_or_default();
        let tasks = store.create_round(
            &round_id,
            &request_json,
            &sites,
            &req.tool_type,
            req.target_force_n,
            &req.plan,
            req.min_bundle_version,
            now_ms(),
        )?;
        drop(store);
        self.kick.notify_one();
        Ok(DispatchRoundReply { round_id, tasks })
    }

    fn fleet_status(&self) -> Result<FleetStatus, CoordError> {
        let store = lock(&self.store);
        let cells = store
            .cells()?
            .into_iter()
            .map(|c| CellView {
                plant: c.plant,
                cell: c.cell,
                live: c.live,
                last_status: c.status,
                open_attempts: c.open_attempts,
            })
            .collect();
        Ok(FleetStatus {
            cells,
            pending_tasks: store.count_tasks("pending")?,
            current_bundles: store.current_bundles()?,
            rollouts: learning::views(&store)?,
        })
    }

    fn announce(&self, tool_type: &str) -> Result<Option<BundleAnnouncement>, CoordError> {
        Ok(lock(&self.store).current_bundle(tool_type)?.map(|b| BundleAnnouncement {
            proto: PROTO_VERSION,
            tool_type: tool_type.into(),
            version: b.listing.version,
            payload_sha256: b.listing.payload_sha256,
            canary: None,
        }))
    }

    fn bundle_command(&self, cmd: BundleCommand) -> Result<(BundleCommandReply, Option<String>), CoordError> {
        let mut announce = None;
        {
            let mut store = lock(&self.store);
            match cmd {
                BundleCommand::List => {}
                BundleCommand::Publish { envelope } => {
                    let bytes = serde_json::to_vec(&envelope).unwrap_or_default();
                    let b =
                        SignedBundle::from_json(&bytes).map_err(|e| CoordError::Request(e.to_string()))?;
                    proto::validate_id("tool_type", &b.manifest.tool_type)
                        .map_err(|e| CoordError::Request(e.to_string()))?;
                    if let Some(k) = &self.cfg.publish_key {
                        b.check_signature(k)
                            .map_err(|e| CoordError::Request(format!("refused to publish: {e}")))?;
                    }
                    store.add_bundle(&listing(&b), &b.to_json())?;
                }
                BundleCommand::Promote { tool_type, version } => {
                    store.promote(&tool_type, version, now_ms())?;
                    announce = Some(tool_type);
                }
                BundleCommand::Rollback { tool_type } => {
                    let key = self.cfg.signing_key.as_ref().ok_or_else(|| {
                        CoordError::Request(
                            "rollback needs the coordinator's signing key (--signing-key)".into(),
                        )
                    })?;
                    let current = store.current_bundle(&tool_type)?.map(|b| b.listing.version);
                    let history = store.promotion_history(&tool_type)?;
                    let Some(&previous) = history.iter().find(|v| Some(**v) != current) else {
                        return Err(CoordError::Request(format!(
                            "{tool_type} has no earlier promoted bundle to roll back to"
                        )));
                    };
                    learning::reissue(&mut store, key, &tool_type, previous, now_ms())?;
                    announce = Some(tool_type);
                }
            }
        }
        let bundles = lock(&self.store).bundles()?.into_iter().map(|r| r.listing).collect();
        Ok((BundleCommandReply { bundles }, announce))
    }
}

fn listing(b: &SignedBundle) -> proto::BundleListing {
    proto::BundleListing {
        tool_type: b.manifest.tool_type.clone(),
        version: b.manifest.version,
        payload_sha256: b.manifest.payload_sha256.clone(),
        current: false,
        created_unix_s: b.manifest.created_unix_s,
        expires_unix_s: b.manifest.expires_unix_s,
    }
}

fn api<T: serde::Serialize>(r: Result<T, CoordError>) -> Vec<u8> {
    let reply = match r {
        Ok(body) => ApiReply::Ok { proto: PROTO_VERSION, body },
        Err(e) => ApiReply::Err { proto: PROTO_VERSION, error: e.to_string() },
    };
    serde_json::to_vec(&reply).unwrap_or_default()
}

fn decode_req<M: WireMessage>(q: &zenoh::query::Query) -> Result<M, CoordError> {
    let bytes = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    proto::decode(&bytes).map_err(|e| CoordError::Request(e.to_string()))
}

async fn reply(q: &zenoh::query::Query, bytes: Vec<u8>) {
    if let Err(e) = q.reply(q.key_expr().clone(), bytes).encoding(Encoding::APPLICATION_JSON).await {
        tracing::debug!("reply failed: {e}");
    }
}

async fn announce(session: &zenoh::Session, a: &BundleAnnouncement) {
    let key = proto::bundle_announce_key(&a.tool_type);
    if let Err(e) = session.put(key, proto::encode(a)).encoding(Encoding::APPLICATION_JSON).await {
        tracing::warn!("bundle announcement failed: {e}");
    }
}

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
async fn dispatch_pass(core: &Core, session: &zenoh::Session) -> Result<(), CoordError> {
    let uncertain = std::mem::take(&mut *lock(&core.uncertain));
    for task in uncertain {
        apply_offer(core, &task, offer(session, &task, core.cfg.offer_timeout).await)?;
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
            if lock(&core.live).contains(&(task.plant.clone(), task.cell.clone())) {
                lock(&core.uncertain).push(task.clone());
            }
        }
    }
    Ok(())
}

/// Runs the coordinator until `shutdown` turns true.
pub async fn run(
    session: zenoh::Session,
    store: Store,
    config: CoordinatorConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<(), CoordError> {
    store.reset_liveness()?;
    let core = Arc::new(Core {
        store: Mutex::new(store),
        statuses: Mutex::new(HashMap::new()),
        live: Mutex::new(HashSet::new()),
        uncertain: Mutex::new(Vec::new()),
        cfg: config.clone(),
        kick: Notify::new(),
    });
    let alive = session
        .liveliness()
        .declare_subscriber(proto::all_cells_key(Channel::Alive))
        .history(true)
        .await
        .map_err(zerr)?;
    let statuses = session.declare_subscriber(proto::all_cells_key(Channel::Status)).await.map_err(zerr)?;
    let results = session.declare_subscriber(proto::all_cells_key(Channel::Result)).await.map_err(zerr)?;
    let learning_sub =
        session.declare_subscriber(proto::all_cells_key(Channel::Learning)).await.map_err(zerr)?;
    let bundles_q = session.declare_queryable("swab/_bundles/*/current").await.map_err(zerr)?;
    let api_q = session.declare_queryable("swab/_coord/**").await.map_err(zerr)?;

    // Dispatch runs in its own task so that slow offers never delay result acknowledgements.
    let dispatcher = {
        let (core, session, mut shutdown) = (core.clone(), session.clone(), shutdown.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(core.cfg.dispatch_period);
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = core.kick.notified() => {}
                    _ = shutdown.changed() => return,
                }
                if let Err(e) = dispatch_pass(&core, &session).await {
                    tracing::warn!("dispatch pass failed: {e}");
                }
            }
        })
    };
    let grace = tokio::time::sleep(config.liveness_grace);
    tokio::pin!(grace);
    let mut grace_done = false;

    loop {
        tokio::select! {
            _ = shutdown.changed() => break,
            _ = &mut grace, if !grace_done => {
                grace_done = true;
                // Cells that died while we were down: handle them as if their liveliness vanished now.
                let cells = lock(&core.store).cells()?;
                for c in cells.into_iter().filter(|c| !lock(&core.live).contains(&(c.plant.clone(), c.cell.clone()))) {
                    core.cell_lost(&c.plant, &c.cell)?;
                }
            }
            s = alive.recv_async() => {
                let Ok(sample) = s else { break };
                let Ok((plant, cell, _)) = proto::parse_cell_key(sample.key_expr().as_str()) else { continue };
                match sample.kind() {
                    SampleKind::Put => {
                        lock(&core.live).insert((plant.clone(), cell.clone()));
                        lock(&core.store).set_live(&plant, &cell, true)?;
                        core.kick.notify_one();
                    }
                    SampleKind::Delete => {
                        lock(&core.live).remove(&(plant.clone(), cell.clone()));
                        let moved = core.cell_lost(&plant, &cell)?;
                        tracing::info!("{plant}/{cell} left; {moved} unstarted tasks re-dispatched");
                    }
                }
            }
            s = statuses.recv_async() => {
                let Ok(sample) = s else { break };
                match proto::decode::<AgentStatus>(&sample.payload().to_bytes()) {
                    Ok(st) => core.on_status(st)?,
                    Err(e) => tracing::warn!("status on {} refused: {e}", sample.key_expr()),
                }
            }
            s = results.recv_async() => {
                let Ok(sample) = s else { break };
                let report: ResultReport = match proto::decode(&sample.payload().to_bytes()) {
                    Ok(r) => r,
                    Err(e) => { tracing::warn!("result on {} refused: {e}", sample.key_expr()); continue }
                };
                // Commit first, then acknowledge: an ack always means the result is on disk.
                let stored = lock(&core.store).ingest_result(&report, now_ms());
                match stored {
                    Ok(newly_stored) => {
                        let ack = ResultAck { proto: PROTO_VERSION, idempotency_key: report.idempotency_key.clone(), newly_stored };
                        let key = proto::cell_key(&report.plant, &report.cell, Channel::ResultAck);
                        if let Err(e) = session.put(key, proto::encode(&ack)).encoding(Encoding::APPLICATION_JSON).await {
                            tracing::debug!("ack put failed: {e}");
                        }
                        if newly_stored {
                            let decided = learning::on_result(&mut lock(&core.store), &config.learning, config.signing_key.as_ref(), &report, now_ms());
                            match decided {
                                Ok(Some(d)) => {
                                    let tool = match &d {
                                        learning::RolloutDecision::Promoted { tool_type, .. }
                                        | learning::RolloutDecision::RolledBack { tool_type, .. } => tool_type.clone(),
                                    };
                                    if let Ok(Some(a)) = core.announce(&tool) {
                                        announce(&session, &a).await;
                                    }
                                }
                                Ok(None) => {}
                                Err(e) => tracing::warn!("rollout decision failed: {e}"),
                            }
                        }
                    }
                    Err(e) => tracing::warn!("result {} not stored: {e}", report.idempotency_key),
                }
            }
            s = learning_sub.recv_async() => {
                let Ok(sample) = s else { break };
                match proto::decode::<LearningStats>(&sample.payload().to_bytes()) {
                    Ok(stats) => match core.on_learning(stats) {
                        Ok(Some(a)) => announce(&session, &a).await,
                        Ok(None) => {}
                        Err(e) => tracing::warn!("learning statistics on {} refused: {e}", sample.key_expr()),
                    },
                    Err(e) => tracing::warn!("learning statistics on {} refused: {e}", sample.key_expr()),
                }
            }
            q = bundles_q.recv_async() => {
                let Ok(q) = q else { break };
                let tool = q.key_expr().as_str().split('/').nth(2).unwrap_or_default().to_string();
                // A canary cell gets the canary; everyone else the current bundle.
                let asker = q.payload().and_then(|p| proto::decode::<BundleQuery>(&p.to_bytes()).ok());
                let envelope = (|| -> Result<Option<Vec<u8>>, CoordError> {
                    let store = lock(&core.store);
                    if let (Some(a), Some(c)) = (&asker, store.active_canary(&tool)?) {
                        if (a.plant.as_str(), a.cell.as_str()) == (c.plant.as_str(), c.cell.as_str()) {
                            return Ok(store.bundle_envelope(&tool, c.version)?);
                        }
                    }
                    Ok(store.current_bundle(&tool)?.map(|b| b.envelope))
                })();
                match envelope {
                    Ok(Some(e)) => reply(&q, e).await,
                    Ok(None) => {}
                    Err(e) => tracing::warn!("bundle lookup failed: {e}"),
                }
            }
            q = api_q.recv_async() => {
                let Ok(q) = q else { break };
                let key = q.key_expr().as_str().to_string();
                // Served by `report::serve` on its own store connection (reports read whole rounds).
                if key == proto::coord_key(CoordEndpoint::Report) {
                    continue;
                }
                let body = if key == proto::coord_key(CoordEndpoint::Dispatch) {
                    api(decode_req::<DispatchRoundRequest>(&q).and_then(|r| core.dispatch_round(r)))
                } else if key == proto::coord_key(CoordEndpoint::Status) {
                    api(core.fleet_status())
                } else if key == proto::coord_key(CoordEndpoint::Results) {
                    api(decode_req::<ResultsQuery>(&q).and_then(|r| {
                        Ok(ResultsReply { results: lock(&core.store).results(r.round_id.as_deref())? })
                    }))
                } else if key == proto::coord_key(CoordEndpoint::Reconcile) {
                    match decode_req::<ReconcileRequest>(&q).and_then(|r| Ok(lock(&core.store).superseded_among(&r.queued)?)) {
                        Ok(cancel) => proto::encode(&ReconcileReply { proto: PROTO_VERSION, cancel }),
                        Err(e) => { tracing::warn!("reconcile refused: {e}"); continue }
                    }
                } else if key == proto::coord_key(CoordEndpoint::Retry) {
                    let r = decode_req::<RetryRequest>(&q).and_then(|r| {
                        let retried = lock(&core.store).retry_incomplete(r.round_id.as_deref(), &r.task_ids)?;
                        tracing::info!("the manager retried {} incomplete tasks: {retried:?}", retried.len());
                        core.kick.notify_one();
                        Ok(RetryReply { retried })
                    });
                    api(r)
                } else if key == proto::coord_key(CoordEndpoint::Bundles) {
                    let r = decode_req::<BundleCommandRequest>(&q).and_then(|r| core.bundle_command(r.command));
                    let body = match r {
                        Ok((reply, announce)) => {
                            if let Some(tool) = announce {
                                if let Ok(Some(a)) = core.announce(&tool) {
                                    self::announce(&session, &a).await;
                                }
                            }
                            Ok(reply)
                        }
                        Err(e) => Err(e),
                    };
                    api(body)
                } else {
                    api::<()>(Err(CoordError::Request(format!("unknown endpoint {key}"))))
                };
                reply(&q, body).await;
            }
        }
    }
    dispatcher.abort();
    Ok(())
}
