//! Harness for end-to-end fleet tests: a coordinator and N simulated agents, each with its own Zenoh
//! session on loopback (multicast scouting off), every await under a timeout.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ed25519_dalek::SigningKey;
use serde::{Deserialize, Serialize};
use swab_agent::fleet::{self, AgentConfig, Shutdown, SwabExecutor, TaskOutcome};
use swab_common::bundle::{BundlePayload, BundleSpec, SignedBundle, VerifiedBundle};
pub mod jepsen;

use swab_common::proto::{
    BundleCommand, BundleCommandReply, DispatchRoundReply, DispatchRoundRequest, FleetStatus, Outcome,
    PlantSelection, ResultMetrics, ResultsReply, Site, SiteSelection, TaskAssignment, PROTO_VERSION,
};
use swab_coordinator::client::ApiClient;
use swab_coordinator::{net, CoordinatorConfig, Store};
use tokio::sync::watch;
use tokio::task::JoinHandle;

pub const TOOL: &str = "sponge-std";
/// Upper bound for any single await in these tests.
pub const STEP: Duration = Duration::from_secs(10);

/// Awaits `f` or fails the test after `d`.
pub async fn within<T>(d: Duration, what: &str, f: impl std::future::IntoFuture<Output = T>) -> T {
    match tokio::time::timeout(d, f.into_future()).await {
        Ok(v) => v,
        Err(_) => panic!("timed out after {d:?}: {what}"),
    }
}

/// A free loopback port, never the same twice in this process (the tests share one).
pub use swab_test_support::free_port;

/// Test bundle payload: a 2x2 closed-loop matrix, valid when finite and Schur stable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TestModel {
    pub a: [[f64; 2]; 2],
}

impl BundlePayload for TestModel {
    const PAYLOAD_TYPE: &'static str = "test-model/1";
    fn validate(&self) -> Result<(), String> {
        if self.a.iter().flatten().any(|v| !v.is_finite()) {
            return Err("non-finite entry".into());
        }
        let (t, d) = (self.a[0][0] + self.a[1][1], self.a[0][0] * self.a[1][1] - self.a[0][1] * self.a[1][0]);
        let disc = t * t / 4.0 - d;
        let rho = if disc >= 0.0 { (t / 2.0).abs() + disc.sqrt() } else { d.sqrt() };
        if rho >= 1.0 {
            return Err(format!("closed loop unstable (spectral radius {rho:.3})"));
        }
        Ok(())
    }
}

/// Test double for the simulated cell: sleeps `swab_time` and returns numbers derived from the task. A swab
/// of a site whose id starts with `faulty-` ends in a safety fault, which latches the cell.
pub struct SleepExecutor {
    pub swab_time: Duration,
    pub executed: Arc<AtomicUsize>,
}

impl SwabExecutor<TestModel> for SleepExecutor {
    fn execute(
        &mut self,
        task: &TaskAssignment,
        bundle: Option<&VerifiedBundle<TestModel>>,
        _live: &fleet::Live,
    ) -> TaskOutcome {
        std::thread::sleep(self.swab_time);
        self.executed.fetch_add(1, Ordering::SeqCst);
        let gain = bundle.map(|b| b.payload.a[0][0]).unwrap_or(0.0);
        if task.site.id.starts_with("faulty-") {
            let fault = "force 31.2 N exceeds the limit 25.0 N (in Track)".to_string();
            return TaskOutcome {
                outcome: Outcome::Incomplete { reason: fault.clone() },
                metrics: None,
                learning: None,
                fault: Some(fault),
                canary_guard: None,
            };
        }
        TaskOutcome {
            outcome: Outcome::Complete,
            metrics: Some(ResultMetrics {
                coverage_pct: 95.0,
                force_rmse_n: 0.1 * task.target_force_n,
                centroid_error_mm: 2.0,
                fuzzy_en: 0.3,
                duration_s: self.swab_time.as_secs_f64(),
            }),
            // Not compact statistics: the coordinator refuses them, as it refused the JSON stand-in.
            learning: Some(gain.to_le_bytes().to_vec()),
            fault: None,
            canary_guard: None,
        }
    }
}

pub fn signing_key() -> SigningKey {
    SigningKey::from_bytes(&[42; 32])
}

/// A cell's identity key in the tests: derived from its name, so tests and stores agree without plumbing.
pub fn cell_identity(plant: &str, cell: &str) -> SigningKey {
    let mut seed = [0u8; 32];
    for (i, chunk) in seed.chunks_mut(8).enumerate() {
        chunk.copy_from_slice(
            &swab_common::proto::stable_hash(&format!("test-cell-{i}:{plant}/{cell}")).to_le_bytes(),
        );
    }
    SigningKey::from_bytes(&seed)
}

/// The tests' operator key, enrolled by [`Coordinator::start`] and [`Coordinator::start_on`] as `tester`
/// and used by [`Client`].
pub fn operator_key() -> SigningKey {
    SigningKey::from_bytes(&[43; 32])
}

/// Enrols the tests' operator in the store at `db`.
pub fn enroll_operator(db: &Path) {
    Store::open(db)
        .expect("store")
        .enroll_operator("tester", &operator_key().verifying_key(), "test", fleet::now_ms())
        .expect("enrol the operator");
}

/// Enrols `plant/cell` (with [`cell_identity`]) in the coordinator's store at `db`, created if absent.
pub fn enroll(db: &Path, plant: &str, cell: &str) {
    Store::open(db)
        .expect("store")
        .enroll_cell(plant, cell, &cell_identity(plant, cell).verifying_key(), "test", fleet::now_ms())
        .expect("enrol");
}

pub fn now_s() -> i64 {
    (fleet::now_ms() / 1000) as i64
}

pub fn bundle(version: u64, a: [[f64; 2]; 2], key: &SigningKey) -> SignedBundle {
    let spec = BundleSpec {
        tool_type: TOOL.into(),
        version,
        created_unix_s: now_s() - 10,
        expires_unix_s: now_s() + 3600,
    };
    SignedBundle::create(&TestModel { a }, &spec, key).expect("valid test bundle")
}

pub struct Coordinator {
    pub session: zenoh::Session,
    stop: watch::Sender<bool>,
    handle: JoinHandle<Result<(), swab_coordinator::CoordError>>,
}

impl Coordinator {
    /// The tests' coordinator config: dispatch every 200 ms, 1 s liveness grace, [`signing_key`].
    pub fn config() -> CoordinatorConfig {
        let mut cfg = CoordinatorConfig::default();
        cfg.dispatch_period = Duration::from_millis(200);
        cfg.liveness_grace = Duration::from_secs(1);
        cfg.signing_key = Some(signing_key());
        cfg
    }

    pub async fn start(port: u16, db: &Path) -> Coordinator {
        Coordinator::start_with(port, db, Coordinator::config()).await
    }

    /// Starts a coordinator listening on loopback `port` with `cfg`.
    pub async fn start_with(port: u16, db: &Path, cfg: CoordinatorConfig) -> Coordinator {
        let session =
            within(STEP, "coordinator session", net::open_peer(&[format!("tcp/127.0.0.1:{port}")], &[]))
                .await
                .expect("coordinator session");
        Coordinator::start_on(session, db, cfg).await
    }

    /// Starts a coordinator on a session the caller opened (e.g. a TLS client of a zenohd router), with
    /// the caller's config.
    pub async fn start_on(session: zenoh::Session, db: &Path, cfg: CoordinatorConfig) -> Coordinator {
        enroll_operator(db);
        let store = Store::open(db).expect("store");
        let (stop, rx) = watch::channel(false);
        let handle = tokio::spawn(swab_coordinator::run(session.clone(), store, cfg, rx));
        Coordinator { session, stop, handle }
    }

    /// Stops it (as a crash: its session closes; nothing is flushed beyond what was committed).
    pub async fn stop(self) {
        let _ = self.stop.send(true);
        let r = within(STEP, "coordinator stop", self.handle).await.expect("join");
        r.expect("coordinator ran cleanly");
        within(STEP, "coordinator close", self.session.close()).await.expect("close");
    }
}

/// An agent config with the tests' quick timings (status and outbox retry every 300 ms, bundle poll and
/// query timeouts 1 s), pinned to [`signing_key`], with the identity [`cell_identity`].
pub fn agent_config(plant: &str, cell: &str, sites: Vec<String>, state_dir: PathBuf) -> AgentConfig {
    let identity = cell_identity(plant, cell);
    let mut cfg =
        AgentConfig::new(plant, cell, TOOL, sites, state_dir, signing_key().verifying_key(), identity);
    cfg.status_period = Duration::from_millis(300);
    cfg.outbox_retry = Duration::from_millis(300);
    cfg.bundle_poll = Duration::from_secs(1);
    cfg.reconcile_timeout = Duration::from_secs(1);
    cfg.query_timeout = Duration::from_secs(1);
    cfg
}

pub struct Agent {
    pub cell: String,
    pub session: zenoh::Session,
    pub executed: Arc<AtomicUsize>,
    stop: watch::Sender<Shutdown>,
    handle: JoinHandle<Result<(), fleet::FleetError>>,
}

pub struct AgentSpec {
    pub plant: String,
    pub cell: String,
    pub sites: Vec<String>,
    pub state_dir: PathBuf,
    pub swab_time: Duration,
}

impl Agent {
    pub async fn start(port: u16, spec: &AgentSpec) -> Agent {
        let session = within(STEP, "agent session", net::open_peer(&[], &[format!("tcp/127.0.0.1:{port}")]))
            .await
            .expect("agent session");
        let cfg = agent_config(&spec.plant, &spec.cell, spec.sites.clone(), spec.state_dir.clone());
        let executed = Arc::new(AtomicUsize::new(0));
        let exec = SleepExecutor { swab_time: spec.swab_time, executed: executed.clone() };
        let (stop, rx) = watch::channel(Shutdown::Run);
        let handle = tokio::spawn(fleet::run::<TestModel, _>(session.clone(), cfg, exec, rx));
        Agent { cell: spec.cell.clone(), session, executed, stop, handle }
    }

    /// Starts an agent on a session the caller opened, with the caller's config (e.g. from settings).
    pub async fn start_on(session: zenoh::Session, cfg: AgentConfig, swab_time: Duration) -> Agent {
        let executed = Arc::new(AtomicUsize::new(0));
        let exec = SleepExecutor { swab_time, executed: executed.clone() };
        let (stop, rx) = watch::channel(Shutdown::Run);
        let cell = cfg.cell.clone();
        let handle = tokio::spawn(fleet::run::<TestModel, _>(session.clone(), cfg, exec, rx));
        Agent { cell, session, executed, stop, handle }
    }

    /// Kills the agent: no more writes, session closed (its liveliness token vanishes).
    pub async fn kill(self) {
        let _ = self.stop.send(Shutdown::Abort);
        let r = within(STEP, "agent abort", self.handle).await.expect("join");
        r.expect("agent ran cleanly");
        within(STEP, "agent close", self.session.close()).await.expect("close");
    }

    /// Graceful stop: the swab in flight finishes, the queue stays on disk.
    pub async fn stop(self) {
        let _ = self.stop.send(Shutdown::Graceful);
        let r = within(STEP, "agent stop", self.handle).await.expect("join");
        r.expect("agent ran cleanly");
        within(STEP, "agent close", self.session.close()).await.expect("close");
    }
}

/// A swabctl-like client on its own session (the coordinator's [`ApiClient`], every call under a timeout).
pub struct Client {
    pub session: zenoh::Session,
    api: ApiClient,
}

impl Client {
    pub async fn connect(port: u16) -> Client {
        let session = within(STEP, "client session", net::open_peer(&[], &[format!("tcp/127.0.0.1:{port}")]))
            .await
            .expect("client session");
        Client::on(session)
    }

    /// A client on a session the caller opened.
    pub fn on(session: zenoh::Session) -> Client {
        Client {
            api: ApiClient::new(session.clone(), Duration::from_secs(3)).with_operator(operator_key()),
            session,
        }
    }

    pub async fn dispatch(
        &self,
        round_id: &str,
        plants: Vec<(String, Vec<Site>)>,
    ) -> Result<DispatchRoundReply, String> {
        let req = DispatchRoundRequest {
            proto: PROTO_VERSION,
            round_id: Some(round_id.into()),
            plants: plants
                .into_iter()
                .map(|(plant, sites)| PlantSelection { plant, selection: SiteSelection::Sites { sites } })
                .collect(),
            tool_type: TOOL.into(),
            target_force_n: 8.0,
            plan: swab_common::plan::ZigzagSpec::default(),
            min_bundle_version: None,
        };
        within(STEP, "dispatch", self.api.dispatch(&req)).await.map_err(|e| e.to_string())
    }

    /// Dispatches a request the caller built (its bundle floor, force, plan).
    pub async fn dispatch_request(&self, req: &DispatchRoundRequest) -> Result<DispatchRoundReply, String> {
        within(STEP, "dispatch", self.api.dispatch(req)).await.map_err(|e| e.to_string())
    }

    /// Lists, shows or cancels rounds.
    pub async fn rounds(
        &self,
        command: swab_common::proto::RoundCommand,
    ) -> Result<swab_common::proto::RoundCommandReply, String> {
        within(STEP, "rounds", self.api.rounds(command)).await.map_err(|e| e.to_string())
    }

    pub async fn status(&self) -> Result<FleetStatus, String> {
        within(STEP, "status", self.api.status()).await.map_err(|e| e.to_string())
    }

    pub async fn results(&self, round: Option<&str>) -> Result<ResultsReply, String> {
        within(STEP, "results", self.api.results(round)).await.map_err(|e| e.to_string())
    }

    pub async fn bundles(&self, command: BundleCommand) -> Result<BundleCommandReply, String> {
        within(STEP, "bundles", self.api.bundles(command)).await.map_err(|e| e.to_string())
    }

    /// The manager's retry of incomplete tasks.
    pub async fn retry(&self, round: Option<&str>, tasks: &[String]) -> Result<Vec<String>, String> {
        within(STEP, "retry", self.api.retry(round, tasks))
            .await
            .map(|r| r.retried)
            .map_err(|e| e.to_string())
    }

    /// Publishes and promotes a bundle.
    pub async fn roll_out(&self, b: &SignedBundle) -> Result<(), String> {
        within(STEP, "roll out", self.api.roll_out(b)).await.map(|_| ()).map_err(|e| e.to_string())
    }

    /// Polls `f` on the fleet status every 100 ms until it holds.
    pub async fn wait_status(
        &self,
        what: &str,
        d: Duration,
        f: impl Fn(&FleetStatus) -> bool,
    ) -> FleetStatus {
        within(d, what, async {
            loop {
                if let Ok(s) = self.status().await {
                    if f(&s) {
                        return s;
                    }
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await
    }

    /// Polls until the round has `n` results.
    pub async fn wait_results(&self, round: &str, n: usize, d: Duration) -> ResultsReply {
        within(d, "results", async {
            loop {
                if let Ok(r) = self.results(Some(round)).await {
                    if r.results.len() >= n {
                        return r;
                    }
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await
    }
}

/// An in-process Zenoh router on loopback that everyone connects to as a client, as in a deployment: the
/// coordinator can go down (or the router restart) while the others stay up.
pub async fn router(port: u16) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"router\"".to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("listen/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
        ("connect/endpoints", "[]".into()),
    ] {
        c.insert_json5(k, &v).expect("router config");
    }
    within(STEP, "router", zenoh::open(c)).await.expect("router")
}

/// A client of the [`router`] on `port`, as cells and the coordinator are in a deployment. Retries the
/// open while the router is not up yet (within [`STEP`]).
pub async fn router_client(port: u16) -> zenoh::Session {
    let mut c = net::peer_config(&[], &[format!("tcp/127.0.0.1:{port}")]).expect("config");
    c.insert_json5("mode", "\"client\"").expect("client mode");
    within(STEP, "client session", async {
        loop {
            match zenoh::open(c.clone()).await {
                Ok(s) => return s,
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        }
    })
    .await
}

/// Puts `bytes` on `key`, sealed by `sealer` when given (a forger's put, or a replay with its captured seal
/// when `attachment` is given instead).
pub async fn sealed_put(
    session: &zenoh::Session,
    key: &str,
    bytes: Vec<u8>,
    sealer: Option<&swab_common::proto::Sealer>,
) {
    let mut b = session.put(key, bytes.clone());
    if let Some(s) = sealer {
        b = b.attachment(s.seal(swab_common::proto::SealContext::Put(key), &bytes, fleet::now_ms()).0);
    }
    within(STEP, "put", b).await.expect("put");
}

/// An assignment nobody dispatched, for `plant/cell`, in round `forged`.
pub fn forged_task(plant: &str, cell: &str, task_id: &str) -> TaskAssignment {
    TaskAssignment {
        proto: PROTO_VERSION,
        idempotency_key: swab_common::proto::idempotency_key(task_id, 0),
        task_id: task_id.into(),
        attempt: 0,
        round_id: "forged".into(),
        plant: plant.into(),
        cell: cell.into(),
        site: site("s1"),
        plan: swab_common::plan::ZigzagSpec::default(),
        target_force_n: 8.0,
        tool_type: TOOL.into(),
        min_bundle_version: None,
        offer_deadline_ms: None,
    }
}

pub fn site(id: &str) -> Site {
    Site {
        id: id.into(),
        zone: 1 + (id.len() % 4) as u8,
        location: format!("line near {id}"),
        area_cm2: 100.0,
    }
}
