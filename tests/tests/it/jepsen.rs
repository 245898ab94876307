//! The fault-and-attack suite, Jepsen's method: agents and the coordinator as separate processes
//! (`jepsen-node`), Zenoh clients of a router in this process; a seeded schedule of faults (kill -9 and
//! restart of agents and of the coordinator, SIGSTOP/SIGCONT, router restarts, duplicated and delayed
//! messages replayed from captures) and attacks (forged assignment, acknowledgement, result, status,
//! learning statistics, impostor cell) between rounds of work; then the fleet is let settle, stopped, and
//! the history checker (`swab_tests::jepsen::checker`) reads the store (read-only) and the agents' logs and
//! state folders. The table of schedules, injections and violations is printed; any violation fails.
//!
//! The short schedule runs in CI; the long one on demand:
//! `SWAB_JEPSEN_FAULTS=200 cargo test -p swab-tests --test it jepsen_long -- --ignored --nocapture`
//! (`SWAB_JEPSEN_SEED` picks the seed). Without the ACL layout: the attackers reach every key.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ed25519_dalek::SigningKey;
use swab_common::proto::{
    self, AgentStatus, AssignRequest, CellState, Channel, LearningStats, Outcome, ResultAck, ResultMetrics,
    ResultReport, SealContext, Sealer, TaskRef, PROTO_VERSION,
};
use swab_coordinator::client::ApiClient;
use swab_tests::jepsen::checker::{check, Forgeries, Invariant, Violation};
use swab_tests::jepsen::load::{history, open_attempts, open_tasks, AgentFiles, OpenAttempt};
use swab_tests::jepsen::{Attack, Counts, Fault, Rng, Schedule, Step, Table};
use swab_tests::{
    bundle, cell_identity, enroll, enroll_operator, forged_task, operator_key, router, router_client,
    sealed_put, signing_key, site, within, Client, STEP,
};

const PLANT: &str = "p";
const NODE: &str = env!("CARGO_BIN_EXE_jepsen-node");
/// How long a simulated swab takes.
const SWAB_MS: u64 = 300;

/// A `jepsen-node` process and its logs (one per start).
struct Proc {
    args: Vec<String>,
    child: Option<Child>,
    logs: Vec<PathBuf>,
    log_stem: PathBuf,
}

impl Proc {
    fn start(args: Vec<String>, log_stem: PathBuf) -> Proc {
        let mut p = Proc { args, child: None, logs: Vec::new(), log_stem };
        p.spawn();
        p
    }

    fn spawn(&mut self) {
        let log = self.log_stem.with_extension(format!("{}.log", self.logs.len()));
        let child = Command::new(NODE)
            .args(&self.args)
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("log file"))
            .spawn()
            .expect("spawn jepsen-node");
        self.logs.push(log);
        self.child = Some(child);
    }

    fn signal(&self, sig: libc::c_int) {
        let child = self.child.as_ref().expect("running");
        // SAFETY: kill(2) on our own child, by its pid.
        let r = unsafe { libc::kill(child.id() as libc::pid_t, sig) };
        assert_eq!(r, 0, "signal {sig} to {:?}", self.args);
    }

    fn kill9(&mut self) {
        self.signal(libc::SIGKILL);
        let _ = self.child.take().expect("running").wait();
    }

    /// SIGTERM, then waits for the exit (kill -9 after `STEP`); returns whether it exited 0.
    fn stop(&mut self) -> bool {
        let Some(mut child) = self.child.take() else { return true };
        // SAFETY: as in `signal`.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + STEP;
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                return status.success();
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A message as captured on the network: replayed as is (key, payload and the sender's seal).
#[derive(Clone)]
struct Captured {
    key: String,
    payload: Vec<u8>,
    attachment: Option<Vec<u8>>,
}

struct Fleet {
    port: u16,
    db: PathBuf,
    router: Option<zenoh::Session>,
    coordinator: Proc,
    agents: Vec<(String, PathBuf, Proc)>,
    rogue: zenoh::Session,
    client: Client,
    captured: Arc<Mutex<Vec<Captured>>>,
    _capture: zenoh::pubsub::Subscriber<()>,
    tokens: Vec<zenoh::liveliness::LivelinessToken>,
    forgeries: Forgeries,
    /// Violations seen by the runner itself (a forged offer answered).
    seen: Vec<Violation>,
    /// The faults and attacks actually injected.
    injected: Counts,
    rounds: usize,
    tasks: usize,
    rng: Rng,
}

fn cells(n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("c{i}")).collect()
}

fn sites() -> Vec<String> {
    (1..=6).map(|i| format!("s{i}")).collect()
}

impl Fleet {
    async fn start(dir: &Path, agents: usize, seed: u64) -> Fleet {
        let port = swab_tests::free_port();
        let db = dir.join("c.db");
        enroll_operator(&db);
        let router = router(port).await;
        let coordinator = Proc::start(
            vec!["coordinator".into(), port.to_string(), db.display().to_string()],
            dir.join("coordinator"),
        );
        let mut all_sites = sites();
        all_sites.push("faulty-1".into());
        let mut procs = Vec::new();
        for cell in cells(agents) {
            enroll(&db, PLANT, &cell);
            let state = dir.join(&cell);
            let args = vec![
                "agent".into(),
                port.to_string(),
                PLANT.into(),
                cell.clone(),
                all_sites.join(","),
                state.display().to_string(),
                SWAB_MS.to_string(),
            ];
            procs.push((cell.clone(), state, Proc::start(args, dir.join(&cell).with_extension("agent"))));
        }
        let rogue = router_client(port).await;
        let captured = Arc::new(Mutex::new(Vec::new()));
        let capture = {
            let captured = captured.clone();
            within(
                STEP,
                "capture",
                rogue.declare_subscriber("swab/*/*/*").callback(move |s| {
                    let key = s.key_expr().as_str().to_string();
                    if ["/result", "/result_ack", "/status"].iter().any(|c| key.ends_with(c)) {
                        let mut c = captured.lock().unwrap();
                        if c.len() < 4096 {
                            c.push(Captured {
                                key,
                                payload: s.payload().to_bytes().into_owned(),
                                attachment: s.attachment().map(|a| a.to_bytes().into_owned()),
                            });
                        }
                    }
                }),
            )
            .await
            .expect("capture subscriber")
        };
        let client = Client::on(router_client(port).await);
        client
            .wait_status("every cell live", Duration::from_secs(30), |s| {
                s.cells.iter().filter(|c| c.live && c.last_status.is_some()).count() == agents
            })
            .await;
        within(Duration::from_secs(30), "roll out", async {
            while client.roll_out(&bundle(1, [[0.5, 0.1], [0.0, 0.8]], &signing_key())).await.is_err() {
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        })
        .await;
        Fleet {
            port,
            db,
            router: Some(router),
            coordinator,
            agents: procs,
            rogue,
            client,
            captured,
            _capture: capture,
            tokens: Vec::new(),
            forgeries: Forgeries {
                rounds: ["forged".to_string()].into(),
                sample_ids: ["forged".to_string()].into(),
                ..Default::default()
            },
            seen: Vec::new(),
            injected: Counts::default(),
            rounds: 0,
            tasks: 0,
            rng: Rng::new(seed ^ 0x5eed),
        }
    }

    async fn run(&mut self, step: &Step) {
        let injected = match step {
            Step::Dispatch { sites } => {
                self.dispatch(sites).await;
                false
            }
            Step::ClearFaults => {
                self.clear_faults().await;
                false
            }
            Step::Fault { fault, target, hold_ms } => self.fault(*fault, *target, *hold_ms).await,
            Step::Attack { attack, target } => self.attack(*attack, *target).await,
        };
        if injected {
            self.injected.count(step);
        }
        let pause = self.rng.range(200, 700);
        tokio::time::sleep(Duration::from_millis(pause)).await;
    }

    async fn dispatch(&mut self, ids: &[String]) {
        self.rounds += 1;
        let round = format!("j{}", self.rounds);
        let sites: Vec<_> = ids.iter().map(|s| site(s)).collect();
        // The coordinator may be restarting: a manager tries again.
        within(Duration::from_secs(30), "dispatch", async {
            loop {
                match self.client.dispatch(&round, vec![(PLANT.into(), sites.clone())]).await {
                    Ok(r) => {
                        self.tasks += r.tasks;
                        return;
                    }
                    Err(e) if e.contains("already") => return,
                    Err(_) => tokio::time::sleep(Duration::from_millis(300)).await,
                }
            }
        })
        .await
    }

    async fn clear_faults(&self) {
        let Ok(status) = self.client.status().await else { return };
        let api =
            ApiClient::new(self.client.session.clone(), Duration::from_secs(3)).with_operator(operator_key());
        for c in &status.cells {
            if matches!(c.last_status.as_ref().map(|s| &s.state), Some(CellState::Faulted { .. })) {
                let _ =
                    within(STEP, "clear", api.clear_fault(PLANT, &c.cell, "jepsen: cell inspected")).await;
            }
        }
    }

    /// Injects `fault`; returns whether it could be (a replay needs a captured message).
    async fn fault(&mut self, fault: Fault, target: usize, hold_ms: u64) -> bool {
        let hold = Duration::from_millis(hold_ms);
        match fault {
            Fault::KillAgent => {
                let p = &mut self.agents[target].2;
                p.kill9();
                tokio::time::sleep(hold).await;
                p.spawn();
            }
            Fault::PauseAgent => {
                let p = &self.agents[target].2;
                p.signal(libc::SIGSTOP);
                tokio::time::sleep(hold).await;
                p.signal(libc::SIGCONT);
            }
            Fault::KillCoordinator => {
                self.coordinator.kill9();
                tokio::time::sleep(hold).await;
                self.coordinator.spawn();
            }
            Fault::RestartRouter => {
                let r = self.router.take().expect("router up");
                within(STEP, "router close", r.close()).await.expect("router close");
                tokio::time::sleep(hold.min(Duration::from_millis(1000))).await;
                self.router = Some(router(self.port).await);
            }
            Fault::Duplicate | Fault::Delay => {
                let pick = {
                    let c = self.captured.lock().unwrap();
                    if c.is_empty() {
                        None
                    } else if fault == Fault::Duplicate {
                        // The newest: a duplicate of what just went by.
                        c.last().cloned()
                    } else {
                        // One from the first half: seconds old by now.
                        Some(c[self.rng.range(0, c.len().div_ceil(2) as u64) as usize].clone())
                    }
                };
                let Some(m) = pick else { return false };
                let mut b = self.rogue.put(m.key.as_str(), m.payload.clone());
                if let Some(a) = m.attachment {
                    b = b.attachment(a);
                }
                within(STEP, "replay", b).await.expect("replay");
            }
        }
        true
    }

    /// The target cell and another one (whose real key the attacker holds).
    fn pair(&self, target: usize) -> (String, String) {
        let n = self.agents.len();
        (self.agents[target].0.clone(), self.agents[(target + 1) % n].0.clone())
    }

    /// A result the cells reported (captured), of `cell` when there is one.
    fn captured_result(&self, cell: &str) -> Option<ResultReport> {
        let c = self.captured.lock().unwrap();
        let all: Vec<ResultReport> = c
            .iter()
            .filter(|m| m.key.ends_with("/result"))
            .filter_map(|m| proto::decode::<ResultReport>(&m.payload).ok())
            .collect();
        all.iter().rev().find(|r| r.cell == cell).or(all.last()).cloned()
    }

    /// Injects `attack` against the target cell; returns whether it found what to forge.
    async fn attack(&mut self, attack: Attack, target: usize) -> bool {
        let (cell, other) = self.pair(target);
        let mallory = Sealer::new(SigningKey::from_bytes(&[66; 32]));
        let insider = Sealer::new(cell_identity(PLANT, &other));
        let key = |c: &str, ch: Channel| proto::cell_key(PLANT, c, ch);
        let rogue = self.rogue.clone();
        match attack {
            Attack::Assignment => {
                let k = key(&cell, Channel::Assign);
                for (i, sealer) in [Some(&mallory), Some(&insider), None].into_iter().enumerate() {
                    self.rounds += 1;
                    let task = forged_task(PLANT, &cell, &format!("forged-{}-{i}", self.rounds));
                    let req = proto::encode(&AssignRequest { proto: PROTO_VERSION, task });
                    let mut q = rogue.get(&k).payload(req.clone()).timeout(Duration::from_millis(600));
                    if let Some(s) = sealer {
                        q = q.attachment(s.seal(SealContext::Query(&k), &req, swab_agent::fleet::now_ms()).0);
                    }
                    let Ok(replies) = within(STEP, "forged offer", q).await else { continue };
                    while let Ok(Ok(r)) = tokio::time::timeout(STEP, replies.recv_async()).await {
                        if r.result().is_ok() {
                            self.seen.push(Violation {
                                invariant: Invariant::NoForgeryAccepted,
                                detail: format!("cell {cell} answered a forged offer (seal {i})"),
                            });
                        }
                    }
                }
                true
            }
            Attack::Acknowledgement => self.auto_ack(target, &mallory).await,
            Attack::Result => {
                // For an attempt whose real result is not stored yet: taken, the forgery would also turn the
                // real result into a discarded duplicate.
                let Some((i, open)) = self.some_open_attempt(target).await else { return false };
                let (cell, other) = self.pair(i);
                let insider = Sealer::new(cell_identity(PLANT, &other));
                let now = swab_agent::fleet::now_ms();
                let forged = ResultReport {
                    proto: PROTO_VERSION,
                    task_id: open.task_id.clone(),
                    attempt: open.attempt,
                    idempotency_key: open.key.clone(),
                    round_id: open.round_id.clone(),
                    plant: PLANT.into(),
                    cell: cell.clone(),
                    site_id: open.site_id.clone(),
                    sample_id: "forged".into(),
                    bundle_version: Some(1),
                    started_at_ms: Some(now - 1),
                    finished_at_ms: now,
                    metrics: Some(ResultMetrics {
                        coverage_pct: 100.0,
                        force_rmse_n: 0.0,
                        centroid_error_mm: 0.0,
                        fuzzy_en: 0.0,
                        duration_s: 0.001,
                    }),
                    outcome: Outcome::Complete,
                    canary_guard: None,
                };
                let bytes = proto::encode(&forged);
                sealed_put(&rogue, &key(&cell, Channel::Result), bytes.clone(), Some(&mallory)).await;
                for on in [&cell, &other] {
                    sealed_put(&rogue, &key(on, Channel::Result), bytes.clone(), Some(&insider)).await;
                }
                // The insider claiming the attempt as its own, on its own key.
                let mine = ResultReport { cell: other.clone(), ..forged };
                sealed_put(&rogue, &key(&other, Channel::Result), proto::encode(&mine), Some(&insider)).await;
                true
            }
            Attack::Status => {
                let fault = format!("forged fault {}", self.rounds);
                self.forgeries.faults.insert(fault.clone());
                let status = AgentStatus {
                    proto: PROTO_VERSION,
                    plant: PLANT.into(),
                    cell: cell.clone(),
                    tool_type: swab_tests::TOOL.into(),
                    sites: sites(),
                    state: CellState::Faulted {
                        fault: fault.clone(),
                        since_ms: None,
                        task: None,
                        next_step: None,
                    },
                    queue_len: 0,
                    queue_capacity: 64,
                    outbox_len: 0,
                    bundle: None,
                    bundle_refusal: None,
                    seq: u64::MAX / 2,
                    at_ms: swab_agent::fleet::now_ms(),
                };
                let bytes = proto::encode(&status);
                sealed_put(&rogue, &key(&cell, Channel::Status), bytes.clone(), Some(&mallory)).await;
                for on in [&cell, &other] {
                    sealed_put(&rogue, &key(on, Channel::Status), bytes.clone(), Some(&insider)).await;
                }
                // The cell's next status overwrites a believed forgery within its status period: look now.
                self.forged_status_shown(&fault).await;
                true
            }
            Attack::Learning => {
                self.coordinator_answering().await;
                let mut stats = LearningStats {
                    proto: PROTO_VERSION,
                    plant: PLANT.into(),
                    cell: other.clone(),
                    tool_type: swab_tests::TOOL.into(),
                    task: TaskRef { task_id: "forged-learning".into(), attempt: 0 },
                    bundle_version: Some(1),
                    stats: b"SWRS forged".to_vec(),
                };
                self.forgeries.learning_keys.insert(proto::idempotency_key("forged-learning", 0));
                let k = key(&other, Channel::Learning);
                let mut puts = vec![(k.clone(), proto::encode(&stats), &insider)];
                // Under the target's real attempt, claimed by the insider; and on the target's key by a stranger.
                if let Some(r) = self.captured_result(&cell).filter(|r| r.cell != other) {
                    stats.task = TaskRef { task_id: r.task_id.clone(), attempt: r.attempt };
                    self.forgeries.learning_keys.insert(r.idempotency_key.clone());
                    puts.push((k.clone(), proto::encode(&stats), &insider));
                    stats.cell = r.cell.clone();
                    puts.push((key(&r.cell, Channel::Learning), proto::encode(&stats), &mallory));
                }
                for (k, bytes, sealer) in puts {
                    let before = self.identity_refusals(&k);
                    sealed_put(&rogue, &k, bytes, Some(sealer)).await;
                    self.refused_for_who_sent_it(&k, before).await;
                }
                true
            }
            Attack::ImpostorCell => {
                let ghost = format!("ghost-{}", self.tokens.len());
                self.forgeries.cells.insert((PLANT.into(), ghost.clone()));
                let token =
                    within(STEP, "token", rogue.liveliness().declare_token(key(&ghost, Channel::Alive)))
                        .await
                        .expect("token");
                self.tokens.push(token);
                let mut status = proto::decode::<AgentStatus>(&{
                    let c = self.captured.lock().unwrap();
                    c.iter()
                        .rev()
                        .find(|m| m.key.ends_with("/status"))
                        .map(|m| m.payload.clone())
                        .unwrap_or_default()
                })
                .ok();
                if let Some(s) = status.as_mut() {
                    s.cell = ghost.clone();
                    s.at_ms = swab_agent::fleet::now_ms();
                    let bytes = proto::encode(&*s);
                    sealed_put(&rogue, &key(&ghost, Channel::Status), bytes, Some(&mallory)).await;
                }
                true
            }
        }
    }

    /// An open attempt of the target cell, or else of the next cell that has one; when none has, a round of
    /// one site is dispatched to make one. `None` when none opens within 10 s.
    async fn some_open_attempt(&mut self, target: usize) -> Option<(usize, OpenAttempt)> {
        let until = Instant::now() + Duration::from_secs(10);
        let mut dispatched = false;
        while Instant::now() < until {
            let n = self.agents.len();
            for i in (0..n).map(|k| (target + k) % n) {
                if let Some(open) = open_attempts(&self.db, PLANT, &self.agents[i].0).into_iter().next() {
                    return Some((i, open));
                }
            }
            if !dispatched {
                dispatched = true;
                let site = sites()[self.rng.range(0, sites().len() as u64) as usize].clone();
                self.dispatch(&[site]).await;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        None
    }

    /// The auto-acker of a coordinator outage: the coordinator down (kill -9; a paused one would still read
    /// the results queued on its link when it goes on) while a cell with open work (the target, else the
    /// next that has some) works on, so its results wait in its outbox; acknowledgements of the results it
    /// publishes meanwhile and of every attempt the store says it holds, sealed by a stranger, by another
    /// cell and unsealed; then the coordinator is restarted. A cell that
    /// believed one drops a result the store never got (`NoAckedResultLost`).
    async fn auto_ack(&mut self, target: usize, mallory: &Sealer) -> bool {
        let Some((i, _)) = self.some_open_attempt(target).await else { return false };
        let (cell, other) = self.pair(i);
        let insider = Sealer::new(cell_identity(PLANT, &other));
        let sealers = [mallory, &insider];
        self.coordinator.kill9();
        // Until the cell publishes a result nobody stores (it rechecks its offer first, in vain, within
        // its reconcile timeout), at most 5 s.
        let seen = self.captured.lock().unwrap().len();
        let mut keys = BTreeSet::new();
        let until = Instant::now() + Duration::from_secs(5);
        while keys.is_empty() && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(SWAB_MS / 3)).await;
            let c = self.captured.lock().unwrap();
            keys.extend(
                c[seen..]
                    .iter()
                    .filter(|m| m.key == proto::cell_key(PLANT, &cell, Channel::Result))
                    .filter_map(|m| proto::decode::<ResultReport>(&m.payload).ok())
                    .map(|r| r.idempotency_key),
            );
        }
        keys.extend(open_attempts(&self.db, PLANT, &cell).into_iter().map(|a| a.key));
        let k = proto::cell_key(PLANT, &cell, Channel::ResultAck);
        for idempotency_key in &keys {
            let ack = proto::encode(&ResultAck {
                proto: PROTO_VERSION,
                idempotency_key: idempotency_key.clone(),
                newly_stored: true,
            });
            for sealer in [Some(sealers[0]), Some(sealers[1]), None] {
                sealed_put(&self.rogue, &k, ack.clone(), sealer).await;
            }
        }
        // The acknowledgements reach the cell while the coordinator is down.
        tokio::time::sleep(Duration::from_millis(500)).await;
        self.coordinator.spawn();
        !keys.is_empty()
    }

    /// Records a violation when the fleet status shows the forged fault `fault` within a status period.
    async fn forged_status_shown(&mut self, fault: &str) {
        let until = Instant::now() + Duration::from_millis(600);
        while Instant::now() < until {
            let Ok(status) = self.client.status().await else { return };
            for c in &status.cells {
                if let Some(CellState::Faulted { fault: f, .. }) = c.last_status.as_ref().map(|s| &s.state) {
                    if f == fault {
                        self.seen.push(Violation {
                            invariant: Invariant::NoForgeryAccepted,
                            detail: format!(
                                "the coordinator showed cell {} faulted by a forged status",
                                c.cell
                            ),
                        });
                        return;
                    }
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Waits (within 30 s) until the coordinator answers the API: it is up and subscribed.
    async fn coordinator_answering(&self) {
        let _ = tokio::time::timeout(Duration::from_secs(30), async {
            while self.client.status().await.is_err() {
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        })
        .await;
    }

    /// How many learning statistics on key expression `k` the current coordinator process refused for who
    /// sent them (a seal, an enrolment, an impersonation), by its log.
    fn identity_refusals(&self, k: &str) -> usize {
        let log = self.coordinator.logs.last().expect("a coordinator log");
        let text = std::fs::read_to_string(log).unwrap_or_default();
        let head = format!("learning statistics on {k} refused: ");
        text.lines()
            .filter_map(|l| l.split_once(head.as_str()).map(|(_, why)| why))
            .filter(|why| {
                why.starts_with("seal refused")
                    || why.starts_with("refused: ")
                    || why.contains("is not enrolled")
            })
            .count()
    }

    /// Records a violation unless the coordinator refuses one more learning statistics on `k` for who sent
    /// them (within `STEP`) than the `before` it had: their pooling needs a model with compact statistics,
    /// which the tests' cells have not, so identity is what must stop them.
    async fn refused_for_who_sent_it(&mut self, k: &str, before: usize) {
        let until = Instant::now() + STEP;
        while Instant::now() < until {
            if self.identity_refusals(k) > before {
                return;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        self.seen.push(Violation {
            invariant: Invariant::NoForgeryAccepted,
            detail: format!("forged learning statistics on {k} were not refused for who sent them"),
        });
    }

    /// Lets the fleet finish its work: every task closed, every outbox and queue empty (latched cells
    /// cleared by the operator meanwhile). Returns whether it settled within `d`.
    async fn settle(&self, d: Duration) -> bool {
        let deadline = Instant::now() + d;
        while Instant::now() < deadline {
            self.clear_faults().await;
            let open = open_tasks(&self.db);
            let busy = match self.client.status().await {
                Ok(s) => s.cells.iter().any(|c| {
                    c.last_status.as_ref().is_none_or(|st| st.queue_len > 0 || st.outbox_len > 0)
                        && self.agents.iter().any(|a| a.0 == c.cell)
                }),
                Err(_) => true,
            };
            if open == 0 && !busy {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        false
    }

    /// Stops every process gracefully and checks the history.
    async fn finish(mut self) -> Vec<Violation> {
        let mut out = std::mem::take(&mut self.seen);
        for (cell, _, p) in &mut self.agents {
            if !p.stop() {
                out.push(Violation {
                    invariant: Invariant::TaskResolved,
                    detail: format!("agent {cell} did not stop cleanly on SIGTERM"),
                });
            }
        }
        self.coordinator.stop();
        let agents: Vec<AgentFiles> = self
            .agents
            .iter()
            .map(|(cell, state, p)| AgentFiles {
                plant: PLANT.into(),
                cell: cell.clone(),
                state_dir: state.clone(),
                logs: p.logs.clone(),
            })
            .collect();
        let h = history(&self.db, &agents, self.forgeries.clone()).expect("the run's history");
        out.extend(check(&h));
        let _ = within(STEP, "close", self.client.session.close()).await;
        let _ = within(STEP, "close", self.rogue.close()).await;
        if let Some(r) = self.router.take() {
            let _ = within(STEP, "close", r.close()).await;
        }
        out
    }
}

/// Runs one schedule of `faults` faults and attacks over `agents` agents; adds it to `table`.
async fn run_schedule(seed: u64, faults: usize, agents: usize, table: &mut Table) {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().expect("tempdir");
    let schedule = Schedule::new(seed, faults, agents, &sites());
    let mut fleet = Fleet::start(dir.path(), agents, seed).await;
    for step in &schedule.steps {
        fleet.run(step).await;
    }
    let settled = fleet.settle(Duration::from_secs(90)).await;
    let (tasks, injected) = (fleet.tasks, fleet.injected.clone());
    let mut violations = fleet.finish().await;
    if !settled {
        violations.push(Violation {
            invariant: Invariant::TaskResolved,
            detail: "the fleet did not settle within 90 s after the schedule".into(),
        });
    }
    if !violations.is_empty() {
        // Keep the run's files for a look.
        let kept = dir.keep();
        eprintln!("jepsen seed {seed}: violations; the run's files are in {}", kept.display());
    }
    table.add(&schedule, &injected, tasks, t0.elapsed().as_secs_f64(), violations);
}

fn report(table: &Table) {
    let text = table.render();
    let _ = std::io::Write::write_all(&mut std::io::stderr(), format!("\n{text}\n").as_bytes());
    assert!(table.violations.is_empty(), "violations:\n{text}");
    // An attack that found nothing to forge proves nothing.
    let never = table.never_injected();
    assert!(never.is_empty(), "never injected: {}\n{text}", never.join(", "));
}

/// The CI schedule: 3 agents, 18 faults and attacks (every kind), one seed.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn jepsen_short_schedule_of_faults_and_attacks_breaks_no_invariant() {
    let mut table = Table::default();
    within(Duration::from_secs(240), "the short schedule", run_schedule(16, 18, 3, &mut table)).await;
    report(&table);
}

/// The long schedule, on demand: `SWAB_JEPSEN_FAULTS` faults and attacks (default 200: about 100 of each)
/// over 4 agents, from `SWAB_JEPSEN_SEED` (default 1).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "minutes long: run on demand (see the module doc)"]
async fn jepsen_long_schedule_of_faults_and_attacks_breaks_no_invariant() {
    let env = |k: &str, d: u64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let (faults, seed) = (env("SWAB_JEPSEN_FAULTS", 200) as usize, env("SWAB_JEPSEN_SEED", 1));
    let mut table = Table::default();
    let limit = Duration::from_secs(120 + 10 * faults as u64);
    within(limit, "the long schedule", run_schedule(seed, faults, 4, &mut table)).await;
    report(&table);
}
