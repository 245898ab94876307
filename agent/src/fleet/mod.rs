//! The agent's link to the fleet over Zenoh (keys and messages in [`swab_common::proto`]).
//!
//! [`run`] holds a liveliness token, publishes status on change and at [`AgentConfig::status_period`],
//! answers the assignment queryable, keeps the accepted queue and the result outbox on disk
//! ([`durable`]), executes the queue on a blocking worker thread through a [`SwabExecutor`] (also while
//! the coordinator is away), retries the outbox until each result is acknowledged, and fetches, verifies
//! and switches in bundles between swabs, keeping the old one and reporting the refusal otherwise.
//! It also serves the cell's swab recordings in bounded chunks ([`recordings`]).

pub mod durable;
pub mod executor;
pub mod recordings;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use ed25519_dalek::VerifyingKey;
use swab_common::bundle::{BundlePayload, SignedBundle, VerifiedBundle};
use swab_common::proto::{
    self, AgentStatus, AssignDecision, AssignReply, AssignRequest, BundleAnnouncement, BundleQuery,
    BundleRef, BundleRefusalReport, CellState, Channel, CoordEndpoint, LearningStats, Outcome, ProtoError,
    ReconcileReply, ReconcileRequest, Refusal, ResultAck, ResultMetrics, TaskAssignment, TaskRef,
    TelemetrySample, PROTO_VERSION,
};
use tokio::sync::{mpsc, watch};
use zenoh::bytes::Encoding;

use durable::{result_for, DurableState};

/// Errors of the fleet link.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error("I/O on {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("corrupt state file {path}: {detail}")]
    Corrupt { path: PathBuf, detail: String },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid agent config: {0}")]
    Config(String),
}

fn zerr(e: impl std::fmt::Display) -> FleetError {
    FleetError::Zenoh(e.to_string())
}

/// How [`run`] is asked to stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shutdown {
    Run,
    /// Finish the swab in flight, keep the queue on disk, flush the outbox once, leave.
    Graceful,
    /// Leave at once, as if the process died: nothing more is written; the swab in flight is reported
    /// incomplete at the next start.
    Abort,
}

/// What a swab produced.
#[derive(Debug, Clone, PartialEq)]
pub struct SwabOutcome {
    pub outcome: Outcome,
    pub metrics: Option<ResultMetrics>,
    /// The swab's learning statistics (EDMD accumulators per region), published on the learning key.
    pub learning: Option<serde_json::Value>,
    /// A latched fault: the cell refuses new tasks until restarted.
    pub fault: Option<String>,
}

/// Runs one swab; called on the agent's blocking worker thread, never on the async runtime.
pub trait SwabExecutor<P>: Send + 'static {
    fn execute(
        &mut self,
        task: &TaskAssignment,
        bundle: Option<&VerifiedBundle<P>>,
        live: &Live,
    ) -> SwabOutcome;
}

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

/// The agent's identity, capabilities and timings.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct AgentConfig {
    pub plant: String,
    pub cell: String,
    pub tool_type: String,
    /// Site ids this cell can reach.
    pub sites: Vec<String>,
    pub state_dir: PathBuf,
    pub queue_capacity: usize,
    /// The bundle signer's public key, pinned.
    pub pinned_key: VerifyingKey,
    pub status_period: Duration,
    pub outbox_retry: Duration,
    pub bundle_poll: Duration,
    /// How long to wait at start for the coordinator's reconciliation before running autonomously.
    pub reconcile_timeout: Duration,
    pub query_timeout: Duration,
    /// Where the executor writes `<task>.mcap` recordings, served on `swab/<p>/<c>/recordings/<task>`
    /// (default `<state_dir>/recordings`, as `swab-agent run` records).
    pub recordings_dir: PathBuf,
}

impl AgentConfig {
    /// A config with the default timings (status 1 Hz, outbox retry 500 ms, bundle poll 5 s).
    pub fn new(
        plant: &str,
        cell: &str,
        tool_type: &str,
        sites: Vec<String>,
        state_dir: PathBuf,
        pinned_key: VerifyingKey,
    ) -> Self {
        AgentConfig {
            plant: plant.into(),
            cell: cell.into(),
            tool_type: tool_type.into(),
            sites,
            recordings_dir: state_dir.join("recordings"),
            state_dir,
            queue_capacity: 64,
            pinned_key,
            status_period: Duration::from_secs(1),
            outbox_retry: Duration::from_millis(500),
            bundle_poll: Duration::from_secs(5),
            reconcile_timeout: Duration::from_secs(2),
            query_timeout: Duration::from_secs(2),
        }
    }

    fn validate(&self) -> Result<(), FleetError> {
        let id =
            |f, v: &str| proto::validate_id(f, v).map_err(|e: ProtoError| FleetError::Config(e.to_string()));
        id("plant", &self.plant)?;
        id("cell", &self.cell)?;
        id("tool_type", &self.tool_type)?;
        for s in &self.sites {
            id("sites[]", s)?;
        }
        if self.queue_capacity == 0 {
            return Err(FleetError::Config("queue_capacity must be at least 1".into()));
        }
        if self.status_period.is_zero() || self.outbox_retry.is_zero() || self.bundle_poll.is_zero() {
            return Err(FleetError::Config(
                "status_period, outbox_retry and bundle_poll must be non-zero".into(),
            ));
        }
        Ok(())
    }
}

/// Telemetry samples buffered between the worker and the publisher (a simulated swab, whose virtual-time
/// run hands over all its samples at once: 95 s at 50 Hz).
const TELEMETRY_QUEUE: usize = 8192;

pub fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

fn now_s() -> i64 {
    (now_ms() / 1000) as i64
}

enum Event {
    StatusChanged,
    ResultReady,
    Learning(LearningStats),
}

struct Bundles<P> {
    current: Option<(Arc<VerifiedBundle<P>>, Vec<u8>)>,
    pending: Option<(Arc<VerifiedBundle<P>>, Vec<u8>)>,
    refusal: Option<BundleRefusalReport>,
}

impl<P> Bundles<P> {
    /// The newest version known (pending or current).
    fn newest(&self) -> Option<&VerifiedBundle<P>> {
        self.pending.as_ref().or(self.current.as_ref()).map(|(b, _)| b.as_ref())
    }
}

struct Shared<P> {
    cfg: AgentConfig,
    state: Mutex<DurableState>,
    wake: Condvar,
    bundles: Mutex<Bundles<P>>,
    in_flight: Mutex<Option<TaskRef>>,
    fault: Mutex<Option<String>>,
    abort: AtomicBool,
    graceful: AtomicBool,
    started: AtomicBool,
    seq: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding the lock leaves consistent data here (every write is done file-first).
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl<P: BundlePayload> Shared<P> {
    fn status(&self) -> AgentStatus {
        let (queue_len, outbox_len) = {
            let s = lock(&self.state);
            (s.queue_len(), s.outbox_len())
        };
        let b = lock(&self.bundles);
        let state = match (lock(&self.fault).clone(), lock(&self.in_flight).clone()) {
            (Some(fault), _) => CellState::Faulted { fault },
            (None, Some(task)) => CellState::Busy { task },
            (None, None) => CellState::Idle,
        };
        AgentStatus {
            proto: PROTO_VERSION,
            plant: self.cfg.plant.clone(),
            cell: self.cfg.cell.clone(),
            tool_type: self.cfg.tool_type.clone(),
            sites: self.cfg.sites.clone(),
            state,
            queue_len,
            queue_capacity: self.cfg.queue_capacity,
            outbox_len,
            bundle: b.current.as_ref().map(|(v, _)| BundleRef {
                tool_type: v.manifest.tool_type.clone(),
                version: v.manifest.version,
                payload_sha256: v.manifest.payload_sha256.clone(),
            }),
            bundle_refusal: b.refusal.clone(),
            seq: self.seq.fetch_add(1, Ordering::Relaxed),
            at_ms: now_ms(),
        }
    }

    /// The assignment queryable's decision for one request.
    fn decide(&self, bytes: &[u8]) -> AssignReply {
        let reply =
            |key: String, decision| AssignReply { proto: PROTO_VERSION, idempotency_key: key, decision };
        let req: AssignRequest = match proto::decode(bytes) {
            Ok(r) => r,
            Err(e) => {
                let key = serde_json::from_slice::<serde_json::Value>(bytes)
                    .ok()
                    .and_then(|v| v["task"]["idempotency_key"].as_str().map(String::from))
                    .unwrap_or_default();
                return reply(key, AssignDecision::Refused(Refusal::Malformed { detail: e.to_string() }));
            }
        };
        let task = req.task;
        let key = task.idempotency_key.clone();
        if task.plant != self.cfg.plant || task.cell != self.cfg.cell {
            return reply(
                key,
                AssignDecision::Refused(Refusal::WrongCell { plant: task.plant, cell: task.cell }),
            );
        }
        if let Some(fault) = lock(&self.fault).clone() {
            return reply(key, AssignDecision::Refused(Refusal::Faulted { fault }));
        }
        if !self.cfg.sites.contains(&task.site.id) {
            return reply(key, AssignDecision::Refused(Refusal::UnknownSite { site_id: task.site.id }));
        }
        {
            let b = lock(&self.bundles);
            let have = b.newest().map(|v| v.manifest.version);
            let ok = task.tool_type == self.cfg.tool_type
                && have.is_some_and(|h| task.min_bundle_version.is_none_or(|m| h >= m));
            if !ok {
                return reply(
                    key,
                    AssignDecision::Refused(Refusal::BundleMissing {
                        tool_type: task.tool_type,
                        required: task.min_bundle_version,
                        have,
                    }),
                );
            }
        }
        let mut s = lock(&self.state);
        if s.knows(&key) {
            return reply(key, AssignDecision::Accepted { queue_len: s.queue_len(), duplicate: true });
        }
        if s.queue_len() >= self.cfg.queue_capacity {
            let queue_len = s.queue_len();
            return reply(
                key,
                AssignDecision::Refused(Refusal::Busy { queue_len, capacity: self.cfg.queue_capacity }),
            );
        }
        if self.abort.load(Ordering::SeqCst) {
            return reply(key, AssignDecision::Refused(Refusal::Faulted { fault: "agent stopping".into() }));
        }
        match s.enqueue(task) {
            Ok(()) => {
                self.wake.notify_all();
                reply(key, AssignDecision::Accepted { queue_len: s.queue_len(), duplicate: false })
            }
            Err(e) => reply(
                key,
                AssignDecision::Refused(Refusal::Faulted { fault: format!("cannot persist the task: {e}") }),
            ),
        }
    }

    /// Verifies a fetched envelope; an accepted bundle waits in `pending` for the next gap between swabs.
    fn offer_bundle(&self, envelope: &[u8]) -> bool {
        let mut b = lock(&self.bundles);
        let current_version = b.newest().map(|v| v.manifest.version);
        let current_digest = b.newest().map(|v| v.manifest.payload_sha256.clone());
        let parsed = SignedBundle::from_json(envelope);
        if let Ok(sb) = &parsed {
            // The bundle we already run, served again: nothing to do, nothing to refuse.
            if Some(sb.manifest.version) == current_version
                && Some(&sb.manifest.payload_sha256) == current_digest.as_ref()
            {
                return false;
            }
        }
        let version = parsed.as_ref().ok().map(|sb| sb.manifest.version);
        let verified = parsed.and_then(|sb| {
            sb.verify::<P>(&self.cfg.pinned_key, current_version, &self.cfg.tool_type, now_s())
        });
        match verified {
            Ok(v) => {
                b.pending = Some((Arc::new(v), envelope.to_vec()));
                b.refusal = None;
                drop(b);
                self.wake.notify_all();
            }
            Err(e) => {
                b.refusal = Some(BundleRefusalReport {
                    tool_type: self.cfg.tool_type.clone(),
                    version,
                    reason: e.to_string(),
                    at_ms: now_ms(),
                });
            }
        }
        true
    }
}

/// The worker: executes the queue in order, switching bundles in only between swabs.
fn worker<P: BundlePayload + Send + Sync + 'static, E: SwabExecutor<P>>(
    shared: Arc<Shared<P>>,
    mut executor: E,
    events: mpsc::UnboundedSender<Event>,
    live: Live,
) -> Result<(), FleetError> {
    loop {
        if shared.abort.load(Ordering::SeqCst) || shared.graceful.load(Ordering::SeqCst) {
            return Ok(());
        }
        // Between swabs: switch in a verified pending bundle.
        let bundle = {
            let mut b = lock(&shared.bundles);
            if let Some((v, envelope)) = b.pending.take() {
                lock(&shared.state).save_bundle(&shared.cfg.tool_type, &envelope)?;
                b.current = Some((v, envelope));
                let _ = events.send(Event::StatusChanged);
            }
            b.current.as_ref().map(|(v, _)| v.clone())
        };
        let next = {
            let s = lock(&shared.state);
            let next = if shared.started.load(Ordering::SeqCst) { s.next_unstarted().cloned() } else { None };
            match next {
                Some(e) => e,
                None => {
                    let _ = shared.wake.wait_timeout(s, Duration::from_millis(100));
                    continue;
                }
            }
        };
        {
            let mut s = lock(&shared.state);
            if shared.abort.load(Ordering::SeqCst) {
                return Ok(());
            }
            s.mark_started(next.seq, now_ms())?;
        }
        let started_at = now_ms();
        let task_ref = TaskRef { task_id: next.task.task_id.clone(), attempt: next.task.attempt };
        *lock(&shared.in_flight) = Some(task_ref.clone());
        let _ = events.send(Event::StatusChanged);
        let out = executor.execute(&next.task, bundle.as_deref(), &live);
        if shared.abort.load(Ordering::SeqCst) {
            return Ok(()); // died mid-swab: the queue file still says "started"
        }
        let version = bundle.as_ref().map(|b| b.manifest.version);
        let report = result_for(&next.task, Some(started_at), now_ms(), version, out.metrics, out.outcome);
        lock(&shared.state).finish(next.seq, report)?;
        *lock(&shared.in_flight) = None;
        if let Some(fault) = out.fault {
            *lock(&shared.fault) = Some(fault);
        }
        if let Some(stats) = out.learning {
            let _ = events.send(Event::Learning(LearningStats {
                proto: PROTO_VERSION,
                plant: shared.cfg.plant.clone(),
                cell: shared.cfg.cell.clone(),
                tool_type: shared.cfg.tool_type.clone(),
                task: task_ref,
                bundle_version: version,
                stats,
            }));
        }
        let _ = events.send(Event::ResultReady);
        let _ = events.send(Event::StatusChanged);
    }
}

async fn put(session: &zenoh::Session, key: &str, bytes: Vec<u8>) {
    // A lost put is retried by its owner (status: next tick; results: outbox retry).
    if let Err(e) = session.put(key, bytes).encoding(Encoding::APPLICATION_JSON).await {
        tracing::debug!("put on {key} failed: {e}");
    }
}

/// Queries `key` and returns the first successful reply's payload.
async fn get_first(
    session: &zenoh::Session,
    key: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
) -> Option<Vec<u8>> {
    let mut builder = session.get(key).timeout(timeout);
    if let Some(p) = payload {
        builder = builder.payload(p).encoding(Encoding::APPLICATION_JSON);
    }
    let replies = builder.await.ok()?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            return Some(sample.payload().to_bytes().into_owned());
        }
    }
    None
}

/// Stops a helper task when the fleet link returns, whichever way it returns.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Runs the agent's fleet link until `shutdown` says otherwise.
pub async fn run<P, E>(
    session: zenoh::Session,
    config: AgentConfig,
    executor: E,
    mut shutdown: watch::Receiver<Shutdown>,
) -> Result<(), FleetError>
where
    P: BundlePayload + Send + Sync + 'static,
    E: SwabExecutor<P>,
{
    config.validate()?;
    let state = DurableState::open(&config.state_dir, now_ms())?;
    let mut bundles = Bundles { current: None, pending: None, refusal: None };
    if let Some(envelope) = state.load_bundle(&config.tool_type)? {
        // The bundle switched in before the restart, re-verified (it may have expired meanwhile).
        match SignedBundle::from_json(&envelope)
            .and_then(|b| b.verify::<P>(&config.pinned_key, None, &config.tool_type, now_s()))
        {
            Ok(v) => bundles.current = Some((Arc::new(v), envelope)),
            Err(e) => {
                bundles.refusal = Some(BundleRefusalReport {
                    tool_type: config.tool_type.clone(),
                    version: None,
                    reason: format!("saved bundle no longer valid: {e}"),
                    at_ms: now_ms(),
                })
            }
        }
    }
    let shared = Arc::new(Shared {
        cfg: config.clone(),
        state: Mutex::new(state),
        wake: Condvar::new(),
        bundles: Mutex::new(bundles),
        in_flight: Mutex::new(None),
        fault: Mutex::new(None),
        abort: AtomicBool::new(false),
        graceful: AtomicBool::new(false),
        started: AtomicBool::new(false),
        seq: AtomicU64::new(0),
    });
    let (ev_tx, mut ev_rx) = mpsc::unbounded_channel();
    let (tm_tx, mut tm_rx) = mpsc::channel::<TelemetrySample>(TELEMETRY_QUEUE);
    let worker_handle = {
        let (shared, tx) = (shared.clone(), ev_tx.clone());
        let live = Live { tx: Some(tm_tx), dropped: AtomicU64::new(0) };
        std::thread::Builder::new()
            .name(format!("swab-worker-{}", config.cell))
            .spawn(move || worker(shared, executor, tx, live))
            .map_err(|e| FleetError::Config(format!("cannot spawn the worker thread: {e}")))?
    };

    let (plant, cell) = (config.plant.as_str(), config.cell.as_str());
    let _token = session
        .liveliness()
        .declare_token(proto::cell_key(plant, cell, Channel::Alive))
        .await
        .map_err(zerr)?;
    let assign =
        session.declare_queryable(proto::cell_key(plant, cell, Channel::Assign)).await.map_err(zerr)?;
    let acks =
        session.declare_subscriber(proto::cell_key(plant, cell, Channel::ResultAck)).await.map_err(zerr)?;
    let announces =
        session.declare_subscriber(proto::bundle_announce_key(&config.tool_type)).await.map_err(zerr)?;
    let _recordings = {
        let q = session.declare_queryable(proto::cell_recordings_key(plant, cell)).await.map_err(zerr)?;
        let server = recordings::RecordingsServer {
            plant: plant.into(),
            cell: cell.into(),
            dir: config.recordings_dir.clone(),
        };
        let shared = shared.clone();
        AbortOnDrop(recordings::spawn(
            q,
            server,
            Arc::new(move || lock(&shared.in_flight).as_ref().map(|t| t.task_id.clone())),
        ))
    };
    let status_key = proto::cell_key(plant, cell, Channel::Status);
    let result_key = proto::cell_key(plant, cell, Channel::Result);
    let learning_key = proto::cell_key(plant, cell, Channel::Learning);
    let telemetry_key = proto::cell_key(plant, cell, Channel::Telemetry);
    let bundle_key = proto::bundle_current_key(&config.tool_type);
    // Who asks for the bundle: a canary cell is served the canary.
    let bundle_query =
        proto::encode(&BundleQuery { proto: PROTO_VERSION, plant: plant.into(), cell: cell.into() });

    // Reconcile: drop queued attempts the coordinator re-dispatched while we were away; run autonomously
    // if it does not answer in time.
    {
        let queued = lock(&shared.state).queued_keys();
        let req = ReconcileRequest { proto: PROTO_VERSION, plant: plant.into(), cell: cell.into(), queued };
        let reply = get_first(
            &session,
            &proto::coord_key(CoordEndpoint::Reconcile),
            Some(proto::encode(&req)),
            config.reconcile_timeout,
        )
        .await;
        if let Some(r) = reply.and_then(|b| proto::decode::<ReconcileReply>(&b).ok()) {
            let mut s = lock(&shared.state);
            for key in r.cancel {
                s.cancel(&key)?;
            }
        }
        shared.started.store(true, Ordering::SeqCst);
        shared.wake.notify_all();
    }
    if let Some(env) =
        get_first(&session, &bundle_key, Some(bundle_query.clone()), config.query_timeout).await
    {
        shared.offer_bundle(&env);
    }

    let mut status_tick = tokio::time::interval(config.status_period);
    let mut outbox_tick = tokio::time::interval(config.outbox_retry);
    let mut bundle_tick = tokio::time::interval(config.bundle_poll);
    bundle_tick.tick().await;
    let mut publish_status = true;
    let mut flush_outbox = true;
    loop {
        if publish_status {
            put(&session, &status_key, proto::encode(&shared.status())).await;
            publish_status = false;
        }
        if flush_outbox {
            let pending: Vec<Vec<u8>> = lock(&shared.state).outbox().map(proto::encode).collect();
            for bytes in pending {
                put(&session, &result_key, bytes).await;
            }
            flush_outbox = false;
        }
        tokio::select! {
            changed = shutdown.changed() => {
                let mode = if changed.is_err() { Shutdown::Graceful } else { *shutdown.borrow() };
                match mode {
                    Shutdown::Run => continue,
                    Shutdown::Abort => {
                        shared.abort.store(true, Ordering::SeqCst);
                        shared.wake.notify_all();
                        return Ok(());
                    }
                    Shutdown::Graceful => break,
                }
            }
            q = assign.recv_async() => {
                let Ok(query) = q else { break };
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let reply = shared.decide(&bytes);
                if let Err(e) = query.reply(query.key_expr().clone(), proto::encode(&reply)).encoding(Encoding::APPLICATION_JSON).await {
                    tracing::debug!("assign reply failed: {e}");
                }
                publish_status = true;
            }
            s = acks.recv_async() => {
                let Ok(sample) = s else { break };
                if let Ok(ack) = proto::decode::<ResultAck>(&sample.payload().to_bytes()) {
                    if !shared.abort.load(Ordering::SeqCst) && lock(&shared.state).acknowledge(&ack.idempotency_key)? {
                        publish_status = true;
                    }
                }
            }
            s = announces.recv_async() => {
                let Ok(sample) = s else { break };
                if let Ok(a) = proto::decode::<BundleAnnouncement>(&sample.payload().to_bytes()) {
                    // A canary for another cell: ours stays until the rollout reaches us.
                    if a.canary.as_ref().is_some_and(|c| (c.plant.as_str(), c.cell.as_str()) != (plant, cell)) {
                        continue;
                    }
                    // Known means the very bundle we run: same version and payload (a rollback re-issues an old payload
                    // under a new version; a stale or clashing one is fetched so that its refusal is reported).
                    let known = lock(&shared.bundles).newest().is_some_and(|v| v.manifest.version == a.version && v.manifest.payload_sha256 == a.payload_sha256);
                    if !known {
                        if let Some(env) = get_first(&session, &bundle_key, Some(bundle_query.clone()), config.query_timeout).await {
                            publish_status |= shared.offer_bundle(&env);
                        }
                    }
                }
            }
            _ = bundle_tick.tick() => {
                if let Some(env) = get_first(&session, &bundle_key, Some(bundle_query.clone()), config.query_timeout).await {
                    publish_status |= shared.offer_bundle(&env);
                }
            }
            e = ev_rx.recv() => match e {
                Some(Event::StatusChanged) => publish_status = true,
                Some(Event::ResultReady) => flush_outbox = true,
                Some(Event::Learning(stats)) => put(&session, &learning_key, proto::encode(&stats)).await,
                None => break,
            },
            Some(sample) = tm_rx.recv() => put(&session, &telemetry_key, proto::encode(&sample)).await,
            _ = status_tick.tick() => publish_status = true,
            _ = outbox_tick.tick() => flush_outbox = lock(&shared.state).outbox_len() > 0,
        }
        if worker_handle.is_finished() && !shared.graceful.load(Ordering::SeqCst) {
            break;
        }
    }
    // Graceful: let the swab in flight finish, then flush once.
    shared.graceful.store(true, Ordering::SeqCst);
    shared.wake.notify_all();
    let joined = tokio::task::spawn_blocking(move || worker_handle.join()).await.map_err(zerr)?;
    let worker_result = joined.map_err(|_| FleetError::Config("the worker thread panicked".into()))?;
    let pending: Vec<Vec<u8>> = lock(&shared.state).outbox().map(proto::encode).collect();
    for bytes in pending {
        put(&session, &result_key, bytes).await;
    }
    put(&session, &status_key, proto::encode(&shared.status())).await;
    worker_result
}
