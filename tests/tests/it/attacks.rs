//! Attacks from a peer on the fleet's Zenoh network without the ACL (plain TCP through a router, the
//! demo's layout): forged assignments, an impostor cell, forged results and learning statistics (with a
//! stranger's key and with another cell's real key), and an auto-acker during a coordinator outage. Each
//! must be refused by the receiver's seal check; the store and the agents show nothing of them.

use std::sync::atomic::Ordering;
use std::time::Duration;

use ed25519_dalek::SigningKey;
use swab_common::proto::{
    self, AgentStatus, AssignRequest, CellState, Channel, LearningStats, Outcome, ResultAck, ResultReport,
    SealContext, Sealer, TaskAssignment, TaskRef, PROTO_VERSION,
};
use swab_coordinator::ratelimit::RateLimit;
use swab_coordinator::{net, CoordinatorConfig};
use swab_tests::*;

const PLANT: &str = "p1";

/// A client of the router, as cells and the coordinator are in a deployment.
async fn peer(port: u16) -> zenoh::Session {
    router_client(port).await
}

async fn agent(port: u16, dir: &std::path::Path, cell: &str, swab_ms: u64) -> Agent {
    enroll(&dir.join("c.db"), PLANT, cell);
    let cfg = agent_config(PLANT, cell, vec!["s1".into(), "s2".into()], dir.join(cell));
    Agent::start_on(peer(port).await, cfg, Duration::from_millis(swab_ms)).await
}

async fn coordinator(port: u16, db: &std::path::Path) -> Coordinator {
    let mut cfg = CoordinatorConfig::default();
    cfg.dispatch_period = Duration::from_millis(200);
    cfg.liveness_grace = Duration::from_secs(1);
    cfg.signing_key = Some(signing_key());
    Coordinator::start_on(peer(port).await, db, cfg).await
}

fn now_ms() -> u64 {
    swab_agent::fleet::now_ms()
}

/// Puts `bytes` on `key`, sealed by `sealer` when given.
async fn put(session: &zenoh::Session, key: &str, bytes: Vec<u8>, sealer: Option<&Sealer>) {
    sealed_put(session, key, bytes, sealer).await
}

fn forged_task(cell: &str, task_id: &str) -> TaskAssignment {
    swab_tests::forged_task(PLANT, cell, task_id)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn forged_messages_without_the_acl_are_refused_by_their_receivers() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _router = router(port).await;
    let db = dir.path().join("c.db");
    let coord = coordinator(port, &db).await;
    let c1 = agent(port, dir.path(), "c1", 1500).await;
    let c2 = agent(port, dir.path(), "c2", 1500).await;
    let client = Client::on(peer(port).await);
    client.wait_status("both cells live", STEP, |s| s.cells.iter().filter(|c| c.live).count() == 2).await;
    client.roll_out(&bundle(1, [[0.5, 0.1], [0.0, 0.8]], &signing_key())).await.expect("roll out");
    client
        .wait_status("both cells live on v1", STEP, |s| {
            s.cells.iter().filter(|c| c.last_status.as_ref().is_some_and(|st| st.bundle.is_some())).count()
                == 2
        })
        .await;

    let mallory = Sealer::new(SigningKey::from_bytes(&[66; 32]));
    // cell-1's own key, as a peer holding cell-1's certificate and key file would.
    let c1_key = Sealer::new(cell_identity(PLANT, "c1"));
    let rogue = peer(port).await;

    // 1. Forged assignments (a stranger's seal, cell-1's seal, none) are never answered nor queued.
    let key = proto::cell_key(PLANT, "c1", Channel::Assign);
    for (i, sealer) in [Some(&mallory), Some(&c1_key), None].into_iter().enumerate() {
        let req =
            proto::encode(&AssignRequest { proto: PROTO_VERSION, task: forged_task("c1", &format!("f{i}")) });
        let mut q = rogue.get(&key).payload(req.clone()).timeout(Duration::from_millis(800));
        if let Some(s) = sealer {
            q = q.attachment(s.seal(SealContext::Query(&key), &req, now_ms()).0);
        }
        let replies = within(STEP, "forged offer", q).await.expect("query");
        let answered = within(STEP, "replies", async {
            let mut n = 0;
            while let Ok(r) = replies.recv_async().await {
                n += usize::from(r.result().is_ok());
            }
            n
        })
        .await;
        assert_eq!(answered, 0, "forged offer {i} was answered");
    }

    // 2. An impostor cell: a liveliness token and a status sealed by a stranger. Never listed.
    let _token = within(
        STEP,
        "token",
        rogue.liveliness().declare_token(proto::cell_key(PLANT, "ghost", Channel::Alive)),
    )
    .await
    .expect("token");
    let ghost = AgentStatus {
        proto: PROTO_VERSION,
        plant: PLANT.into(),
        cell: "ghost".into(),
        tool_type: TOOL.into(),
        sites: vec!["s1".into(), "s2".into()],
        state: CellState::Idle,
        queue_len: 0,
        queue_capacity: 64,
        outbox_len: 0,
        bundle: None,
        bundle_refusal: None,
        seq: 0,
        at_ms: now_ms(),
    };
    put(&rogue, &proto::cell_key(PLANT, "ghost", Channel::Status), proto::encode(&ghost), Some(&mallory))
        .await;
    // cell-1 claiming that cell-2 is faulted, on cell-1's key and on cell-2's.
    let mut faulted = ghost.clone();
    faulted.cell = "c2".into();
    faulted.state =
        CellState::Faulted { fault: "forged".into(), since_ms: None, task: None, next_step: None };
    for on in ["c1", "c2"] {
        put(&rogue, &proto::cell_key(PLANT, on, Channel::Status), proto::encode(&faulted), Some(&c1_key))
            .await;
    }

    // 3. While each cell swabs, forged results for its attempt: a stranger's on the cell's own key, and
    //    cell-1's real key on both keys for cell-2's attempt.
    client.dispatch("r1", vec![(PLANT.into(), vec![site("s1"), site("s2")])]).await.expect("dispatch");
    let busy = client
        .wait_status("both cells busy", STEP, |s| {
            s.cells
                .iter()
                .filter(|c| {
                    matches!(c.last_status.as_ref().map(|st| &st.state), Some(CellState::Busy { .. }))
                })
                .count()
                == 2
        })
        .await;
    let mut ran = std::collections::HashMap::new();
    for c in &busy.cells {
        let Some(CellState::Busy { task }) = c.last_status.as_ref().map(|s| s.state.clone()) else {
            continue;
        };
        ran.insert(task.task_id.clone(), c.cell.clone());
        let forged = ResultReport {
            proto: PROTO_VERSION,
            task_id: task.task_id.clone(),
            attempt: task.attempt,
            idempotency_key: proto::idempotency_key(&task.task_id, task.attempt),
            round_id: "r1".into(),
            plant: PLANT.into(),
            cell: c.cell.clone(),
            site_id: "s1".into(),
            sample_id: "forged".into(),
            bundle_version: Some(1),
            started_at_ms: Some(now_ms()),
            finished_at_ms: now_ms(),
            metrics: Some(proto::ResultMetrics {
                coverage_pct: 100.0,
                force_rmse_n: 0.001,
                centroid_error_mm: 0.0,
                fuzzy_en: 0.0,
                duration_s: 1.0,
            }),
            outcome: Outcome::Complete,
            canary_guard: None,
        };
        let bytes = proto::encode(&forged);
        put(&rogue, &proto::cell_key(PLANT, &c.cell, Channel::Result), bytes.clone(), Some(&mallory)).await;
        if c.cell == "c2" {
            for on in ["c1", "c2"] {
                put(&rogue, &proto::cell_key(PLANT, on, Channel::Result), bytes.clone(), Some(&c1_key)).await;
            }
            // cell-1 claiming cell-2's attempt as its own, on its own key.
            let mut mine = forged.clone();
            mine.cell = "c1".into();
            let key = proto::cell_key(PLANT, "c1", Channel::Result);
            put(&rogue, &key, proto::encode(&mine), Some(&c1_key)).await;
        }
        // Forged learning statistics for the same attempt, from cell-1's key on its own key expression.
        let stats = LearningStats {
            proto: PROTO_VERSION,
            plant: PLANT.into(),
            cell: "c1".into(),
            tool_type: TOOL.into(),
            task: TaskRef { task_id: task.task_id.clone(), attempt: task.attempt },
            bundle_version: Some(1),
            stats: b"SWRS forged".to_vec(),
        };
        if c.cell == "c2" {
            let key = proto::cell_key(PLANT, "c1", Channel::Learning);
            put(&rogue, &key, proto::encode(&stats), Some(&c1_key)).await;
        }
    }
    let r1 = client.wait_results("r1", 2, Duration::from_secs(15)).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    let all = client.results(Some("r1")).await.unwrap().results;
    assert_eq!(all.len(), 2, "one result per task: {all:?}");
    for r in r1.results.iter().chain(&all) {
        let m = r.report.metrics.as_ref().expect("metrics");
        assert_eq!(m.force_rmse_n, 0.8, "a forged result was stored: {:?}", r.report);
        assert_ne!(r.report.sample_id, "forged");
        assert_eq!(
            Some(&r.report.cell),
            ran.get(&r.report.task_id),
            "stored under a cell that did not run it"
        );
    }
    let status = client.status().await.unwrap();
    assert!(status.cells.iter().all(|c| c.cell != "ghost"), "the impostor is listed: {:?}", status.cells);
    assert!(
        status
            .cells
            .iter()
            .all(|c| !matches!(c.last_status.as_ref().map(|s| &s.state), Some(CellState::Faulted { .. }))),
        "a forged fault was believed"
    );
    assert_eq!(
        c1.executed.load(Ordering::SeqCst) + c2.executed.load(Ordering::SeqCst),
        2,
        "only the two real tasks ran"
    );

    // 4. An auto-acker during a coordinator outage: acks every result it sees, with a stranger's seal and
    //    with none. The agents keep their results until the real coordinator acknowledges them.
    client.dispatch("r2", vec![(PLANT.into(), vec![site("s1")])]).await.expect("dispatch r2");
    client
        .wait_status("r2 running", STEP, |s| {
            s.cells.iter().any(|c| matches!(c.last_status.as_ref().map(|st| &st.state), Some(CellState::Busy { task }) if task.task_id.starts_with("r2")))
        })
        .await;
    coord.stop().await;
    let results =
        within(STEP, "sub", rogue.declare_subscriber(proto::all_cells_key(Channel::Result))).await.unwrap();
    let acked = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let acker = {
        let (rogue, mallory, acked) =
            (rogue.clone(), Sealer::new(SigningKey::from_bytes(&[66; 32])), acked.clone());
        tokio::spawn(async move {
            while let Ok(s) = results.recv_async().await {
                let Ok(r) = proto::decode::<ResultReport>(&s.payload().to_bytes()) else { continue };
                let ack = ResultAck {
                    proto: PROTO_VERSION,
                    idempotency_key: r.idempotency_key,
                    newly_stored: true,
                };
                let key = proto::cell_key(&r.plant, &r.cell, Channel::ResultAck);
                put(&rogue, &key, proto::encode(&ack), Some(&mallory)).await;
                put(&rogue, &key, proto::encode(&ack), None).await;
                acked.fetch_add(1, Ordering::SeqCst);
            }
        })
    };
    tokio::time::sleep(Duration::from_millis(3000)).await;
    assert!(acked.load(Ordering::SeqCst) > 0, "the auto-acker saw no result to acknowledge");
    let coord = coordinator(port, &db).await;
    let r2 = client.wait_results("r2", 1, Duration::from_secs(15)).await;
    assert_eq!(r2.results.len(), 1, "the result acknowledged by the auto-acker was still delivered");
    acker.abort();
    c1.stop().await;
    c2.stop().await;
    coord.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn only_an_enrolled_operator_changes_the_fleet_and_every_command_is_audited() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    let session = peer_of(port).await;
    let api = |key: Option<SigningKey>| {
        let c = swab_coordinator::client::ApiClient::new(session.clone(), Duration::from_secs(3));
        match key {
            Some(k) => c.with_operator(k),
            None => c,
        }
    };
    let req = |round: &str| proto::DispatchRoundRequest {
        proto: PROTO_VERSION,
        round_id: Some(round.into()),
        plants: vec![proto::PlantSelection {
            plant: PLANT.into(),
            selection: proto::SiteSelection::Sites { sites: vec![site("s1")] },
        }],
        tool_type: TOOL.into(),
        target_force_n: 8.0,
        plan: swab_common::plan::ZigzagSpec::default(),
        min_bundle_version: None,
    };
    // Reads need no key.
    within(STEP, "status", api(None).status()).await.expect("an unsigned read is answered");
    let unsigned = within(STEP, "dispatch", api(None).dispatch(&req("r-unsigned"))).await;
    assert!(unsigned.as_ref().is_err_and(|e| e.to_string().contains("unsigned")), "{unsigned:?}");
    let stranger = SigningKey::from_bytes(&[66; 32]);
    let forged = within(STEP, "dispatch", api(Some(stranger)).dispatch(&req("r-stranger"))).await;
    assert!(forged.as_ref().is_err_and(|e| e.to_string().contains("not an enrolled operator")), "{forged:?}");
    let ok = within(STEP, "dispatch", api(Some(operator_key())).dispatch(&req("r-ok"))).await;
    assert!(ok.is_ok(), "{ok:?}");
    let rounds: Vec<String> = within(STEP, "results", api(None).results(None))
        .await
        .expect("results")
        .results
        .into_iter()
        .map(|r| r.report.round_id)
        .collect();
    assert!(rounds.is_empty(), "no swab ran: {rounds:?}");
    let audit = swab_coordinator::Store::open(&db).unwrap().audit(10).unwrap();
    assert_eq!(audit.len(), 1, "only the obeyed command is in the trail: {audit:?}");
    assert_eq!((audit[0].1.as_str(), audit[0].2.as_str()), ("tester", "round dispatch"));
    assert!(audit[0].3.contains("r-ok"), "{audit:?}");
    coord.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_peer_flooding_the_api_is_refused_while_every_other_peer_is_answered() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    let session = peer_of(port).await;
    let client = |key: Option<SigningKey>| {
        let c = swab_coordinator::client::ApiClient::new(session.clone(), Duration::from_secs(3));
        match key {
            Some(k) => c.with_operator(k),
            None => c,
        }
    };
    // A script in a loop, sealing with its own key: far more queries than the budget (burst 100, 50/s).
    let flooder = client(Some(SigningKey::from_bytes(&[77; 32])));
    let n = 400;
    let (mut answered, mut limited) = (0, 0);
    within(Duration::from_secs(60), "the flood", async {
        for _ in 0..n {
            match flooder.status().await {
                Ok(_) => answered += 1,
                Err(e) if e.to_string().contains("rate limit") => limited += 1,
                Err(e) => panic!("unexpected refusal: {e}"),
            }
        }
    })
    .await;
    let budget = RateLimit::default();
    assert!(limited > 0, "{n} queries, none refused");
    assert!(answered >= budget.burst as usize, "the burst is answered: {answered} of {n}");
    // The others are not slowed by it: the operator's own key, and unsealed reads.
    within(STEP, "operator status", client(Some(operator_key())).status())
        .await
        .expect("the operator is answered");
    within(STEP, "unsealed status", client(None).status()).await.expect("an unsealed read is answered");
    coord.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_cell_revoked_while_it_runs_is_offered_no_more_work() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    enroll(&db, PLANT, "c1");
    let cfg = agent_config(PLANT, "c1", vec!["s1".into(), "s2".into()], dir.path().join("c1"));
    let agent = Agent::start_on(peer_of(port).await, cfg, Duration::from_millis(100)).await;
    let client = Client::connect(port).await;
    client.wait_status("c1 live", STEP, |s| s.cells.iter().any(|c| c.live && c.last_status.is_some())).await;
    client.roll_out(&bundle(1, [[0.5, 0.1], [0.0, 0.8]], &signing_key())).await.expect("roll out");
    client.dispatch("r1", vec![(PLANT.into(), vec![site("s1")])]).await.expect("dispatch");
    client.wait_results("r1", 1, Duration::from_secs(10)).await;
    assert!(swab_coordinator::Store::open(&db).unwrap().revoke_cell(PLANT, "c1").unwrap());
    tokio::time::sleep(Duration::from_millis(800)).await;
    client.dispatch("r2", vec![(PLANT.into(), vec![site("s2")])]).await.expect("dispatch r2");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert!(client.results(Some("r2")).await.unwrap().results.is_empty(), "a revoked cell swabbed");
    assert_eq!(agent.executed.load(Ordering::SeqCst), 1, "only the task before the revocation ran");
    agent.stop().await;
    coord.stop().await;
}

async fn peer_of(port: u16) -> zenoh::Session {
    within(STEP, "peer", net::open_peer(&[], &[format!("tcp/127.0.0.1:{port}")])).await.expect("peer")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_latched_fault_is_cleared_only_by_an_enrolled_operator_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    enroll(&db, PLANT, "c1");
    let cfg = agent_config(PLANT, "c1", vec!["faulty-1".into(), "s1".into()], dir.path().join("c1"));
    let agent = Agent::start_on(peer_of(port).await, cfg, Duration::from_millis(100)).await;
    let client = Client::connect(port).await;
    client.wait_status("c1 live", STEP, |s| s.cells.iter().any(|c| c.live && c.last_status.is_some())).await;
    client.roll_out(&bundle(1, [[0.5, 0.1], [0.0, 0.8]], &signing_key())).await.expect("roll out");
    client.dispatch("r1", vec![(PLANT.into(), vec![site("faulty-1")])]).await.expect("dispatch");
    let faulted = client
        .wait_status("c1 faulted", STEP, |s| {
            s.cells
                .iter()
                .any(|c| matches!(c.last_status.as_ref().map(|s| &s.state), Some(CellState::Faulted { .. })))
        })
        .await;
    let state = faulted.cells[0].last_status.as_ref().unwrap().state.clone();
    let CellState::Faulted { fault, since_ms, task, next_step } = state else { unreachable!() };
    assert!(fault.contains("31.2 N"), "{fault}");
    assert!(since_ms.is_some_and(|t| t <= now_ms()), "since when: {since_ms:?}");
    assert_eq!(task.map(|t| t.task_id), Some("r1-0000".to_string()));
    assert!(next_step.is_some_and(|n| n.contains("swabctl cell clear")));

    // Work for the faulted cell waits.
    client.dispatch("r2", vec![(PLANT.into(), vec![site("s1")])]).await.expect("dispatch r2");
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert!(client.results(Some("r2")).await.unwrap().results.is_empty(), "a faulted cell swabbed");

    // Not by a stranger: neither on the cell's key directly, nor through the coordinator's API.
    let rogue = peer_of(port).await;
    let key = proto::cell_key(PLANT, "c1", Channel::Clear);
    let cmd = proto::encode(&proto::ClearFaultCommand {
        proto: PROTO_VERSION,
        plant: PLANT.into(),
        cell: "c1".into(),
        operator: "mallory".into(),
        reason: "trust me".into(),
    });
    let mallory = Sealer::new(SigningKey::from_bytes(&[66; 32]));
    let q = rogue
        .get(&key)
        .payload(cmd.clone())
        .attachment(mallory.seal(SealContext::Query(&key), &cmd, now_ms()).0)
        .timeout(Duration::from_millis(800));
    let replies = within(STEP, "forged clear", q).await.unwrap();
    while let Ok(r) = within(STEP, "reply", replies.recv_async()).await {
        assert!(r.result().is_err(), "a forged clear was answered");
    }
    let unsigned = swab_coordinator::client::ApiClient::new(rogue.clone(), Duration::from_secs(3));
    assert!(within(STEP, "clear", unsigned.clear_fault(PLANT, "c1", "trust me")).await.is_err());
    let still = client.status().await.unwrap();
    assert!(matches!(still.cells[0].last_status.as_ref().map(|s| &s.state), Some(CellState::Faulted { .. })));

    // By the operator, with a reason: cleared, recorded, and the waiting work runs.
    let api = swab_coordinator::client::ApiClient::new(rogue.clone(), Duration::from_secs(3))
        .with_operator(operator_key());
    let reply = within(STEP, "clear", api.clear_fault(PLANT, "c1", "tool inspected, sponge replaced"))
        .await
        .expect("cleared");
    assert!(reply.cleared.is_some_and(|f| f.contains("31.2 N")));
    let r2 = client.wait_results("r2", 1, Duration::from_secs(10)).await;
    assert_eq!(r2.results[0].report.outcome, Outcome::Complete);
    let audit = swab_coordinator::Store::open(&db).unwrap().audit(10).unwrap();
    assert!(
        audit.iter().any(|a| a.1 == "tester" && a.2 == "cell clear" && a.3.contains("sponge replaced")),
        "{audit:?}"
    );
    agent.stop().await;
    coord.stop().await;
}
