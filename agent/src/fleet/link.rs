//! The fleet link's service loop ([`run`]): declares the cell's keys, reconciles, then waits for the next
//! message or tick, parses it into a [`Request`] and applies it; a request that fails is logged and
//! refused, and the loop goes on. The loop ends on a stop, a closed subscription, or a worker that died.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use swab_common::bundle::BundlePayload;
use swab_common::proto::{
    self, BundleQuery, Channel, ReplayGuard, Seal, SealContext, TelemetrySample, PROTO_VERSION,
};
use tokio::sync::{mpsc, watch};
use zenoh::bytes::{Encoding, ZBytes};

use super::durable::DurableState;
use super::handlers::{bundle, reconcile, Ack, Announce, Assign, Clear, Request};
use super::shared::{lock, Shared};
use super::{now_ms, recordings, worker, AgentConfig, FleetError, Live, Shutdown, SwabExecutor};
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
    /// Who asks for the bundle: a canary cell is served the canary.
    bundle_query: Vec<u8>,
    pub publish_status: bool,
    pub flush_outbox: bool,
    /// Refuses replayed coordinator messages.
    guard: ReplayGuard,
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
        let bundle_query =
            proto::encode(&BundleQuery { proto: PROTO_VERSION, plant: plant.into(), cell: cell.into() });
        Link {
            session,
            shared,
            keys,
            bundle_query,
            publish_status: true,
            flush_outbox: true,
            guard: ReplayGuard::default(),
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
    /// replies are logged and ignored.
    pub async fn get_first(&self, key: &str, payload: Option<Vec<u8>>, timeout: Duration) -> Option<Vec<u8>> {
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

    /// The current bundle's envelope as the coordinator serves it to this cell.
    pub async fn fetch_bundle(&self) -> Option<Vec<u8>> {
        self.get_first(&self.keys.bundle, Some(self.bundle_query.clone()), self.shared.cfg.query_timeout)
            .await
    }

    async fn publish_status_now(&self) {
        self.put(&self.keys.status, proto::encode(&self.shared.status())).await;
    }

    async fn publish_outbox(&self) {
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
        let (shared, tx, live) = (shared.clone(), ev_tx.clone(), Live::to(tm_tx));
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
    reconcile::at_start(&link).await?;
    bundle::poll(&mut link).await;

    let mut status_tick = tokio::time::interval(config.status_period);
    let mut outbox_tick = tokio::time::interval(config.outbox_retry);
    let mut bundle_tick = tokio::time::interval(config.bundle_poll);
    bundle_tick.tick().await;
    loop {
        link.publish_pending().await;
        let request = tokio::select! {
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
            _ = bundle_tick.tick() => Request::PollBundle,
            e = ev_rx.recv() => match e {
                Some(event) => Request::Worker(event),
                None => break,
            },
            Some(sample) = tm_rx.recv() => Request::Telemetry(sample),
            _ = status_tick.tick() => Request::StatusTick,
            _ = outbox_tick.tick() => Request::OutboxTick,
        };
        link.handle(request).await;
        if worker_handle.is_finished() && !shared.graceful.load(Ordering::SeqCst) {
            break;
        }
    }
    // Graceful: let the swab in flight finish, then flush once.
    shared.graceful.store(true, Ordering::SeqCst);
    shared.wake.notify_all();
    let joined =
        tokio::task::spawn_blocking(move || worker_handle.join()).await.map_err(FleetError::WorkerJoin)?;
    let worker_result = joined.map_err(|_| FleetError::WorkerPanicked)?;
    link.publish_outbox().await;
    link.publish_status_now().await;
    worker_result
}
