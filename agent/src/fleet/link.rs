//! The fleet link's service loop ([`run`]): declares the cell's keys, reconciles, then waits for the next
//! message or tick, parses it into a [`Request`] and applies it; a request that fails is logged and
//! refused, and the loop goes on. The loop ends on a stop, a closed subscription, or a worker that died.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use swab_common::bundle::BundlePayload;
use swab_common::proto::{
    self, BundleQuery, BundleRef, Channel, ReplayGuard, Seal, SealContext, TelemetrySample, PROTO_VERSION,
};
use tokio::sync::{mpsc, watch};
use zenoh::bytes::{Encoding, ZBytes};

use super::durable::DurableState;
use super::handlers::{bundle, publish, reconcile, Ack, Announce, Assign, Clear, Request};
use super::oplog::Presence;
use super::shared::{lock, Shared};
use super::{now_ms, recordings, status_file, worker, AgentConfig, FleetError, Live, Shutdown, SwabExecutor};
use swab_common::proto::SealError;

/// Telemetry samples buffered between the worker and the publisher (a simulated swab, whose virtual-time
/// run hands over all its samples at once: 95 s at 50 Hz).
const TELEMETRY_QUEUE: usize = 8192;

/// The keys the link publishes on.
pub(super) struct Keys {
    pub status: String,
    pub result: String,
    pub learning: String,
    pub telemetry: String,
    pub bundle: String,
}

/// What the handlers work with: the session, the shared state, and what to publish before the next wait.
pub(super) struct Link<P> {
    session: zenoh::Session,
    pub shared: Arc<Shared<P>>,
    pub keys: Keys,
    pub publish_status: bool,
    pub flush_outbox: bool,
    /// Refuses replayed coordinator messages.
    guard: ReplayGuard,
    /// Connection changes already logged.
    presence: std::sync::Mutex<Presence>,
    /// Set when the coordinator answers again after a silence, or the session regains a link: the queue
    /// is reconciled before the next wait (the coordinator may have taken queued attempts back meanwhile).
    reconnected: std::sync::atomic::AtomicBool,
}

/// A message as it arrived: its key, payload and seal attachment, checked by [`Link::check_coordinator_seal`].
pub(super) struct Inbound {
    pub key: String,
    pub payload: Vec<u8>,
    pub attachment: Option<Vec<u8>>,
}

impl Inbound {
    pub fn of_sample(sample: &zenoh::sample::Sample) -> Self {
        Inbound {
            key: sample.key_expr().as_str().to_string(),
            payload: sample.payload().to_bytes().into_owned(),
            attachment: sample.attachment().map(attachment_bytes),
        }
    }

    pub fn of_query(query: &zenoh::query::Query) -> Self {
        Inbound {
            key: query.key_expr().as_str().to_string(),
            payload: query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default(),
            attachment: query.attachment().map(attachment_bytes),
        }
    }
}

fn attachment_bytes(a: &ZBytes) -> Vec<u8> {
    a.to_bytes().into_owned()
}

impl<P: BundlePayload> Link<P> {
    fn new(session: zenoh::Session, shared: Arc<Shared<P>>) -> Self {
        let cfg = &shared.cfg;
        let (plant, cell) = (cfg.plant.as_str(), cfg.cell.as_str());
        let keys = Keys {
            status: proto::cell_key(plant, cell, Channel::Status),
            result: proto::cell_key(plant, cell, Channel::Result),
            learning: proto::cell_key(plant, cell, Channel::Learning),
            telemetry: proto::cell_key(plant, cell, Channel::Telemetry),
            bundle: proto::bundle_current_key(&cfg.tool_type),
        };
        Link {
            session,
            shared,
            keys,
            publish_status: true,
            flush_outbox: true,
            guard: ReplayGuard::default(),
            presence: std::sync::Mutex::new(Presence::default()),
            reconnected: std::sync::atomic::AtomicBool::new(false),
        }
    }

    /// Seals `payload` for `context` with the cell's key: the attachment and its sequence number.
    pub fn seal(&self, context: SealContext<'_>, payload: &[u8]) -> (Vec<u8>, u64) {
        self.shared.sealer.seal(context, payload, now_ms())
    }

    /// Checks that `m` was sealed by the pinned coordinator key for `context`, and is no replay.
    pub fn check_coordinator_seal(
        &mut self,
        context: SealContext<'_>,
        m: &Inbound,
    ) -> Result<Seal, SealError> {
        let seal = proto::unseal(m.attachment.as_deref(), context, &m.payload)?;
        seal.expect_signer(&self.shared.cfg.pinned_key)?;
        self.guard.check(&seal, context, now_ms())?;
        Ok(seal)
    }

    /// Publishes on `key`, sealed; a lost put is retried by its owner (status: next tick; results: outbox
    /// retry).
    pub async fn put(&self, key: &str, bytes: Vec<u8>) {
        let (seal, _) = self.seal(SealContext::Put(key), &bytes);
        if let Err(e) =
            self.session.put(key, bytes).encoding(Encoding::APPLICATION_JSON).attachment(seal).await
        {
            tracing::debug!("put on {key} failed: {e}");
        }
    }

    /// Queries `key` (sealed) and returns the first reply sealed by the coordinator for this query; other
    /// replies are logged and ignored. Whether the coordinator answered is logged when it changes.
    pub async fn get_first(&self, key: &str, payload: Option<Vec<u8>>, timeout: Duration) -> Option<Vec<u8>> {
        let answer = self.first_sealed_reply(key, payload, timeout).await;
        let what = if key == self.keys.bundle { "bundle query" } else { "reconcile query" };
        if lock(&self.presence).coordinator(&self.shared.cfg, answer.is_some(), what) {
            self.reconnected.store(true, Ordering::SeqCst);
        }
        answer
    }

    async fn first_sealed_reply(
        &self,
        key: &str,
        payload: Option<Vec<u8>>,
        timeout: Duration,
    ) -> Option<Vec<u8>> {
        let payload = payload.unwrap_or_default();
        let (seal, request_seq) = self.seal(SealContext::Query(key), &payload);
        let mut builder = self.session.get(key).timeout(timeout).attachment(seal);
        if !payload.is_empty() {
            builder = builder.payload(payload).encoding(Encoding::APPLICATION_JSON);
        }
        let replies = builder.await.ok()?;
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else { continue };
            let bytes = sample.payload().to_bytes().into_owned();
            let attachment = sample.attachment().map(attachment_bytes);
            let checked =
                proto::unseal(attachment.as_deref(), SealContext::Reply { key, request_seq }, &bytes)
                    .and_then(|s| s.expect_signer(&self.shared.cfg.pinned_key));
            match checked {
                Ok(()) => return Some(bytes),
                Err(e) => {
                    let cfg = &self.shared.cfg;
                    tracing::warn!(plant = %cfg.plant, cell = %cfg.cell, "reply on {key} ignored: {e}");
                }
            }
        }
        None
    }

    /// The current bundle's envelope as the coordinator serves it to this cell, or its
    /// [`proto::BundleUnchanged`] when the newest bundle this cell holds is that very one. The query says who
    /// asks (a canary cell is served the canary) and what it holds.
    pub async fn fetch_bundle(&self) -> Option<Vec<u8>> {
        let cfg = &self.shared.cfg;
        let have = self.held_bundle();
        let query =
            BundleQuery { proto: PROTO_VERSION, plant: cfg.plant.clone(), cell: cfg.cell.clone(), have };
        self.get_first(&self.keys.bundle, Some(proto::encode(&query)), cfg.query_timeout).await
    }

    /// The newest bundle this cell holds (running or waiting to switch in), as a bundle query names it.
    pub(crate) fn held_bundle(&self) -> Option<BundleRef> {
        lock(&self.shared.bundles).newest().map(|b| BundleRef {
            tool_type: b.manifest.tool_type.clone(),
            version: b.manifest.version,
            payload_sha256: b.manifest.payload_sha256.clone(),
        })
    }

    pub(super) async fn publish_status_now(&self) {
        let status = self.shared.status();
        // What `swab-agent status` reads; a status that cannot be written is not worth stopping the cell.
        if let Err(e) = status_file::write(&self.shared.cfg, &status) {
            let cfg = &self.shared.cfg;
            tracing::warn!(plant = %cfg.plant, cell = %cfg.cell, "status file not written: {e}");
        }
        self.put(&self.keys.status, proto::encode(&status)).await;
    }

    /// Logs a change in the session's links (the first router or peer reached, the last one lost).
    pub(super) async fn check_session(&self) {
        let info = self.session.info();
        let peers = info.peers_zid().await.count();
        let routers = info.routers_zid().await.count();
        if lock(&self.presence).zenoh(&self.shared.cfg, peers, routers) {
            self.reconnected.store(true, Ordering::SeqCst);
        }
    }

    /// Whether a reconnect happened since the last call.
    pub(super) fn take_reconnected(&self) -> bool {
        self.reconnected.swap(false, Ordering::SeqCst)
    }

    pub(super) async fn publish_outbox(&self) {
        let pending: Vec<Vec<u8>> = lock(&self.shared.state).outbox().map(proto::encode).collect();
        for bytes in pending {
            self.put(&self.keys.result, bytes).await;
        }
    }

    /// What the last requests asked to be published.
    async fn publish_pending(&mut self) {
        if self.publish_status {
            self.publish_status_now().await;
            self.publish_status = false;
        }
        if self.flush_outbox {
            self.publish_outbox().await;
            self.flush_outbox = false;
        }
    }
}

impl<P: BundlePayload + Send + Sync + 'static> Link<P> {
    /// Applies one request; a failure refuses that request only, logged with the cell and the task.
    async fn handle(&mut self, request: Request) {
        let (name, subject) = (request.name(), request.subject());
        if let Err(e) = request.apply(self).await {
            let cfg = &self.shared.cfg;
            let about = subject.map(|s| format!(" for {s}")).unwrap_or_default();
            tracing::warn!("cell {}/{}: {name}{about} refused: {e}", cfg.plant, cfg.cell);
        }
    }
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
    let bundles = bundle::restore::<P>(&state, &config)?;
    let shared = Arc::new(Shared::new(config.clone(), state, bundles));
    let (ev_tx, mut ev_rx) = mpsc::unbounded_channel();
    let (tm_tx, mut tm_rx) = mpsc::channel::<TelemetrySample>(TELEMETRY_QUEUE);
    let worker_handle = {
        let (shared, tx, live) = (shared.clone(), ev_tx.clone(), Live::to(tm_tx, shared.retract.clone()));
        std::thread::Builder::new()
            .name(format!("swab-worker-{}", config.cell))
            .spawn(move || worker::run(shared, executor, tx, live))
            .map_err(FleetError::WorkerSpawn)?
    };

    let (plant, cell) = (config.plant.as_str(), config.cell.as_str());
    let _token = session
        .liveliness()
        .declare_token(proto::cell_key(plant, cell, Channel::Alive))
        .await
        .map_err(FleetError::zenoh("declare the liveliness token"))?;
    let assign = session
        .declare_queryable(proto::cell_key(plant, cell, Channel::Assign))
        .await
        .map_err(FleetError::zenoh("declare the assignment queryable"))?;
    let clears = session
        .declare_queryable(proto::cell_key(plant, cell, Channel::Clear))
        .await
        .map_err(FleetError::zenoh("declare the fault-clearing queryable"))?;
    let acks = session
        .declare_subscriber(proto::cell_key(plant, cell, Channel::ResultAck))
        .await
        .map_err(FleetError::zenoh("subscribe to result acks"))?;
    let announces = session
        .declare_subscriber(proto::bundle_announce_key(&config.tool_type))
        .await
        .map_err(FleetError::zenoh("subscribe to bundle announcements"))?;
    let _recordings = {
        let q = session
            .declare_queryable(proto::cell_recordings_key(plant, cell))
            .await
            .map_err(FleetError::zenoh("declare the recordings queryable"))?;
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

    let mut link = Link::new(session, shared.clone());
    link.check_session().await;
    reconcile::at_start(&link).await?;
    bundle::poll(&mut link).await;
    swab_host::service::ready(&format!("cell {plant}/{cell}: running"));
    tracing::info!(plant = %plant, cell = %cell, "fleet link running");

    let mut status_tick = tokio::time::interval(config.status_period);
    let mut outbox_tick = tokio::time::interval(config.outbox_retry);
    let mut bundle_tick = tokio::time::interval(config.bundle_poll);
    bundle_tick.tick().await;
    // A graceful stop under way: when the swab in flight is retracted if it has not finished.
    let mut stop: Option<Stop> = None;
    let mut shutdown_closed = false;
    let mut stop_poll = tokio::time::interval(STOP_POLL);
    loop {
        link.publish_pending().await;
        let request = tokio::select! {
            changed = shutdown.changed(), if !shutdown_closed => {
                // The sender gone: nobody can ask any more, so stop gracefully.
                shutdown_closed = changed.is_err();
                let mode = if shutdown_closed { Shutdown::Graceful } else { *shutdown.borrow() };
                match mode {
                    Shutdown::Run => continue,
                    Shutdown::Abort => {
                        shared.abort.store(true, Ordering::SeqCst);
                        shared.wake.notify_all();
                        return Ok(());
                    }
                    Shutdown::Graceful | Shutdown::Retract => {
                        let s = stop.get_or_insert_with(|| Stop::begin(&shared));
                        if mode == Shutdown::Retract && !s.retracting {
                            s.retract(&shared);
                        }
                        continue;
                    }
                }
            }
            _ = stop_poll.tick(), if stop.is_some() => {
                let s = stop.as_mut().expect("guarded by stop.is_some()");
                if worker_handle.is_finished() {
                    break;
                }
                if !s.retracting && s.deadline_passed() {
                    s.retract(&shared);
                }
                continue;
            }
            q = assign.recv_async() => match q {
                Ok(query) => Request::Assign(Box::new(Assign::parse(query))),
                Err(_) => break,
            },
            q = clears.recv_async() => match q {
                Ok(query) => Request::Clear(Box::new(Clear::parse(query))),
                Err(_) => break,
            },
            s = acks.recv_async() => match s {
                Ok(sample) => Request::Ack(Ack::parse(&sample)),
                Err(_) => break,
            },
            s = announces.recv_async() => match s {
                Ok(sample) => Request::Announce(Announce::parse(&sample)),
                Err(_) => break,
            },
            _ = bundle_tick.tick(), if stop.is_none() => Request::PollBundle,
            e = ev_rx.recv() => match e {
                Some(event) => Request::Worker(event),
                None => break,
            },
            Some(sample) = tm_rx.recv() => Request::Telemetry(sample),
            _ = status_tick.tick() => Request::StatusTick,
            _ = outbox_tick.tick() => Request::OutboxTick,
        };
        link.handle(request).await;
        if link.take_reconnected() {
            reconcile::on_reconnect(&mut link).await;
        }
        if worker_handle.is_finished() && stop.is_none() {
            break;
        }
    }
    // Graceful (or the worker died): no new work; the swab in flight finishes, then the outbox is flushed.
    let stop = stop.unwrap_or_else(|| Stop::begin(&shared));
    let joined =
        tokio::task::spawn_blocking(move || worker_handle.join()).await.map_err(FleetError::WorkerJoin)?;
    let worker_result = joined.map_err(|_| FleetError::WorkerPanicked)?;
    // Telemetry of the last swab still goes out (live views see its end).
    while let Ok(sample) = tm_rx.try_recv() {
        publish::telemetry(&link, &sample).await;
    }
    while let Ok(event) = ev_rx.try_recv() {
        publish::worker_event(&mut link, event).await;
    }
    let (acked, left) = flush_outbox(&mut link, &acks).await;
    link.publish_status_now().await;
    if let Err(e) = status_file::write_stopped(&shared.cfg, &shared.status()) {
        tracing::warn!(plant = %plant, cell = %cell, "status file not written: {e}");
    }
    let queued = lock(&shared.state).queue_len();
    tracing::info!(
        plant = %plant, cell = %cell, acked, unacknowledged = left, queued,
        "stopped after {:.1} s: {acked} results acknowledged during the stop, {left} kept in the outbox and \
         {queued} unstarted tasks kept queued on disk (both resumed at the next start)",
        stop.began.elapsed().as_secs_f64()
    );
    worker_result
}

/// How often a graceful stop checks whether the worker is done or its time ran out.
const STOP_POLL: Duration = Duration::from_millis(20);

/// A graceful stop under way.
struct Stop {
    began: tokio::time::Instant,
    /// When the swab in flight is retracted if it is still running.
    deadline: tokio::time::Instant,
    retracting: bool,
}

impl Stop {
    /// Stops taking work: the worker starts nothing more, the assignment handler refuses new tasks.
    fn begin<P: BundlePayload>(shared: &Shared<P>) -> Stop {
        let cfg = &shared.cfg;
        shared.graceful.store(true, Ordering::SeqCst);
        shared.wake.notify_all();
        let in_flight = lock(&shared.in_flight).clone();
        let queued = lock(&shared.state).queue_len();
        let why = format!("stopping: takes no new task, {queued} queued kept on disk");
        swab_host::service::stopping(&why);
        match &in_flight {
            Some(t) => tracing::info!(
                plant = %cfg.plant, cell = %cfg.cell, task = %t.task_id, attempt = t.attempt, queued,
                "stop asked: taking no new task; the swab in flight finishes or is retracted within {:.1} s \
                 ([timings] stop_timeout_ms)",
                cfg.stop_timeout.as_secs_f64()
            ),
            None => tracing::info!(
                plant = %cfg.plant, cell = %cfg.cell, queued,
                "stop asked: taking no new task; no swab in flight"
            ),
        }
        let began = tokio::time::Instant::now();
        Stop { began, deadline: began + cfg.stop_timeout, retracting: false }
    }

    fn deadline_passed(&self) -> bool {
        tokio::time::Instant::now() >= self.deadline
    }

    /// Asks the swab in flight (if any) to retract now.
    fn retract<P: BundlePayload>(&mut self, shared: &Shared<P>) {
        self.retracting = true;
        shared.retract.store(true, Ordering::SeqCst);
        let cfg = &shared.cfg;
        if let Some(t) = lock(&shared.in_flight).clone() {
            swab_host::service::status(&format!("stopping: retracting task {}", t.task_id));
            tracing::warn!(
                plant = %cfg.plant, cell = %cfg.cell, task = %t.task_id, attempt = t.attempt,
                "stop: the swab in flight did not finish within {:.1} s; retracting it (reported incomplete)",
                self.began.elapsed().as_secs_f64()
            );
        }
    }
}

/// Sends the outbox and waits up to [`AgentConfig::stop_flush`] for its acknowledgements, resending every
/// [`AgentConfig::outbox_retry`]; returns (acknowledged, left in the outbox). Nothing is lost either way:
/// the outbox is on disk.
async fn flush_outbox<P: BundlePayload>(
    link: &mut Link<P>,
    acks: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) -> (usize, usize) {
    let shared = link.shared.clone();
    let cfg = &shared.cfg;
    let outbox_len = || lock(&shared.state).outbox_len();
    let mut acked = 0;
    let deadline = tokio::time::Instant::now() + cfg.stop_flush;
    let mut resend = tokio::time::interval(cfg.outbox_retry);
    while outbox_len() > 0 {
        tokio::select! {
            _ = tokio::time::sleep_until(deadline) => break,
            _ = resend.tick() => link.publish_outbox().await,
            s = acks.recv_async() => {
                let Ok(sample) = s else { break };
                let ack = Ack::parse(&sample);
                let task = ack.task().map(String::from);
                match ack.acknowledge(link) {
                    Ok(true) => {
                        acked += 1;
                        tracing::info!(
                            plant = %cfg.plant, cell = %cfg.cell, key = task.as_deref().unwrap_or(""),
                            "stop: result acknowledged by the coordinator"
                        );
                    }
                    Ok(false) => {}
                    Err(e) => tracing::warn!(
                        plant = %cfg.plant, cell = %cfg.cell, "stop: result ack refused: {e}"
                    ),
                }
            }
        }
    }
    (acked, outbox_len())
}
