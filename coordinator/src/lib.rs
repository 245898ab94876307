//! The fleet coordinator.
//!
//! Layout: [`store`] (SQLite, WAL: the single source of truth), [`run`] (the Zenoh service: it routes the
//! cells' events to their handlers, `events`, and the `swabctl` API under `swab/_coord/` to one handler per
//! endpoint, `api`; dispatch with load balancing and re-dispatch runs beside them), [`learning`] (fleet
//! learning and canary rollout), [`bundle_file`] (signing a model set, the checks before publishing),
//! [`report`] (round reports), [`samples`] (sample records: quality verdicts, follow-up rounds, times),
//! [`export`] (CSV), [`client`] (the API as `swabctl` sees it),
//! [`net`] (loopback/peer session configs). The `swab-coordinator` binary only parses arguments and calls
//! into this library.

mod api;
mod auth;
pub mod bundle_file;
pub mod client;
mod core;
pub mod deploy;
mod dispatch;
mod error;
mod events;
pub mod export;
pub mod learning;
pub mod net;
pub mod ratelimit;
pub mod report;
pub mod samples;
pub mod settings;
mod sites;
pub mod store;
pub mod tables;
pub mod web;

use std::sync::Arc;
use std::time::Duration;

use ed25519_dalek::{SigningKey, VerifyingKey};
use swab_common::proto::{self, Channel};
use tokio::sync::watch;

pub use error::CoordError;
pub use sites::SiteRegistry;
pub use store::{Store, StoreError};

/// Timings and keys.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct CoordinatorConfig {
    /// How often pending tasks are offered again.
    pub dispatch_period: Duration,
    /// How long an offer waits for the cell's answer; also the offer's deadline (`offer_deadline_ms`): a
    /// cell refuses an offer that reaches it later.
    pub offer_timeout: Duration,
    /// An offer still unanswered after this long is closed (`expired`) and its task offered again.
    pub offer_expiry: Duration,
    /// `status` lists an assigned task as stuck when its open attempt is older than this.
    pub stuck_after: Duration,
    /// After start, how long to wait for liveliness tokens before treating absent cells as gone.
    pub liveness_grace: Duration,
    /// The coordinator's key: seals everything it tells the cells (they pin its public key) and signs
    /// refits and re-issued bundles. [`run`] refuses to start without it.
    pub signing_key: Option<SigningKey>,
    /// When set, published envelopes must carry a valid signature by this key.
    pub publish_key: Option<VerifyingKey>,
    /// Fleet learning and canary rollout (needs `signing_key`).
    pub learning: learning::LearningConfig,
    /// What a sampling round may ask of the cells.
    pub dispatch: DispatchLimits,
    /// How fast each peer may query the API ([`ratelimit`]).
    pub api_rate: ratelimit::RateLimit,
    /// The sites each plant has: a round naming another is refused.
    pub sites: SiteRegistry,
    /// The limits of a swab's quality verdict on its sample record.
    pub quality: samples::QualityCriteria,
}

/// Bounds on a plant manager's sampling round, checked before anything is stored: a robot is never sent
/// a force it was not identified for, and a round cannot flood the store and the cells.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DispatchLimits {
    /// The contact force range a round may ask for, N. The default 1..15 N covers the forces the cell's
    /// models are identified over (1..13.5 N sweeps around the paper's 10 N) and stays well inside the
    /// safety envelope's 25 N fault limit.
    pub min_target_force_n: f64,
    pub max_target_force_n: f64,
    /// Tasks (sites) in one round.
    pub max_round_tasks: usize,
}

impl Default for DispatchLimits {
    fn default() -> Self {
        DispatchLimits { min_target_force_n: 1.0, max_target_force_n: 15.0, max_round_tasks: 500 }
    }
}

impl DispatchLimits {
    /// The refusal of a round asking `force_n` over `tasks` sites, or `None` when it is within bounds.
    pub fn refusal(&self, force_n: f64, tasks: usize) -> Option<String> {
        if !(force_n >= self.min_target_force_n && force_n <= self.max_target_force_n) {
            return Some(format!(
                "target force {force_n} N is outside the dispatch range {}..{} N ([dispatch] \
                 min_target_force_n / max_target_force_n); nothing was dispatched",
                self.min_target_force_n, self.max_target_force_n
            ));
        }
        if tasks > self.max_round_tasks {
            return Some(format!(
                "the round has {tasks} sites, more than the limit of {} ([dispatch] max_round_tasks); split it \
                 into smaller rounds; nothing was dispatched",
                self.max_round_tasks
            ));
        }
        None
    }
}

impl Default for CoordinatorConfig {
    fn default() -> Self {
        CoordinatorConfig {
            dispatch_period: Duration::from_millis(250),
            offer_timeout: Duration::from_secs(2),
            offer_expiry: Duration::from_secs(30),
            stuck_after: Duration::from_secs(30 * 60),
            liveness_grace: Duration::from_secs(2),
            signing_key: None,
            publish_key: None,
            learning: learning::LearningConfig::default(),
            dispatch: DispatchLimits::default(),
            api_rate: ratelimit::RateLimit::default(),
            sites: SiteRegistry::default(),
            quality: samples::QualityCriteria::default(),
        }
    }
}

/// Subscribes to one channel of every cell.
async fn subscribe(
    session: &zenoh::Session,
    channel: Channel,
) -> Result<zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>, CoordError>
{
    let key = proto::all_cells_key(channel);
    let what = format!("subscribing to {key}");
    session.declare_subscriber(key).await.map_err(CoordError::zenoh(what))
}

/// Runs the coordinator until `shutdown` turns true.
pub async fn run(
    session: zenoh::Session,
    store: Store,
    config: CoordinatorConfig,
    shutdown: watch::Receiver<bool>,
) -> Result<(), CoordError> {
    run_with_dashboard(session, store, config, None, shutdown).await
}

/// [`run`], serving the plant manager's dashboard ([`web`]) beside it when one is given.
pub async fn run_with_dashboard(
    session: zenoh::Session,
    store: Store,
    config: CoordinatorConfig,
    dashboard: Option<web::Dashboard>,
    mut shutdown: watch::Receiver<bool>,
) -> Result<(), CoordError> {
    let sealer = proto::Sealer::new(config.signing_key.clone().ok_or(CoordError::NoSigningKey)?);
    store.reset_liveness()?;
    let core = Arc::new(core::Core::new(store, config.clone(), auth::Auth::new(sealer)));
    let dashboard = match dashboard {
        Some(d) => {
            let (core, session, shutdown) = (core.clone(), session.clone(), shutdown.clone());
            Some(tokio::spawn(web::serve(core, session, d, shutdown)))
        }
        None => None,
    };
    let alive = session
        .liveliness()
        .declare_subscriber(proto::all_cells_key(Channel::Alive))
        .history(true)
        .await
        .map_err(CoordError::zenoh("subscribing to the cells' liveliness"))?;
    let statuses = subscribe(&session, Channel::Status).await?;
    let results = subscribe(&session, Channel::Result).await?;
    let learning_sub = subscribe(&session, Channel::Learning).await?;
    let bundles_q = session
        .declare_queryable("swab/_bundles/*/current")
        .await
        .map_err(CoordError::zenoh("declaring the bundle queryable"))?;
    let api_q = session
        .declare_queryable("swab/_coord/**")
        .await
        .map_err(CoordError::zenoh("declaring the API queryable"))?;

    // Dispatch runs in its own task so that slow offers never delay result acknowledgements. A stop ends
    // it between two offers, never between an offer and the recording of its answer.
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
                if let Err(e) = dispatch::dispatch_pass(&core, &session, &shutdown).await {
                    tracing::warn!("dispatch pass failed: {e}");
                }
                if *shutdown.borrow() {
                    return;
                }
            }
        })
    };
    swab_host::service::ready("coordinator running");
    if !config.sites.is_configured() {
        tracing::warn!("no site map ([sites] is empty): a round may name any site, and new ones are stored");
    }
    tracing::info!("coordinator running");
    let grace = tokio::time::sleep(config.liveness_grace);
    tokio::pin!(grace);
    let mut grace_done = false;

    loop {
        tokio::select! {
            _ = shutdown.changed() => break,
            _ = &mut grace, if !grace_done => {
                grace_done = true;
                events::on_grace_over(&core);
            }
            s = alive.recv_async() => {
                let Ok(sample) = s else { break };
                events::on_alive(&core, &sample);
            }
            s = statuses.recv_async() => {
                let Ok(sample) = s else { break };
                events::on_status(&core, &sample);
            }
            s = results.recv_async() => {
                let Ok(sample) = s else { break };
                events::on_result(&core, &session, &sample).await;
            }
            s = learning_sub.recv_async() => {
                let Ok(sample) = s else { break };
                events::on_learning(&core, &session, &sample).await;
            }
            q = bundles_q.recv_async() => {
                let Ok(q) = q else { break };
                events::on_bundle_query(&core, &q).await;
            }
            q = api_q.recv_async() => {
                let Ok(q) = q else { break };
                api::serve(&core, &session, &q).await;
            }
        }
    }
    stop(&core, &session, dispatcher, &statuses, &results).await;
    if let Some(mut d) = dashboard {
        match tokio::time::timeout(Duration::from_secs(5), &mut d).await {
            Ok(Ok(Err(e))) => tracing::warn!("{e}"),
            Ok(Err(e)) => tracing::warn!("dashboard task failed: {e}"),
            Err(_) => {
                d.abort();
                tracing::warn!("dashboard did not stop within 5 s: cut short");
            }
            Ok(Ok(Ok(()))) => {}
        }
    }
    Ok(())
}

/// The graceful end of [`run`]: the offer in flight is answered and recorded (the dispatcher stops between
/// offers, bounded by the offer timeout), then the statuses and results already received are committed
/// and the results acknowledged, so that nothing a cell sent before the stop waits for the next start.
async fn stop(
    core: &core::Core,
    session: &zenoh::Session,
    dispatcher: tokio::task::JoinHandle<()>,
    statuses: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    results: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) {
    swab_host::service::stopping("coordinator stopping: finishing the offer and the commits in flight");
    tracing::info!("coordinator stopping: finishing the offer in flight, committing what was received");
    let bound = core.cfg.offer_timeout + Duration::from_secs(1);
    let abort = dispatcher.abort_handle();
    if tokio::time::timeout(bound, dispatcher).await.is_err() {
        abort.abort();
        tracing::warn!("coordinator stopping: the dispatch pass did not end within {bound:?}; cut short");
    }
    let mut statuses_done = 0;
    while let Ok(Some(sample)) = statuses.try_recv() {
        events::on_status(core, &sample);
        statuses_done += 1;
    }
    let mut results_done = 0;
    while let Ok(Some(sample)) = results.try_recv() {
        events::on_result(core, session, &sample).await;
        results_done += 1;
    }
    tracing::info!(
        statuses = statuses_done,
        results = results_done,
        "coordinator stopped: {results_done} results and {statuses_done} statuses received before the stop \
         committed"
    );
}
