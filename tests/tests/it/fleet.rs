//! End-to-end: a coordinator and simulated agents, each on its own Zenoh session over loopback.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::time::Duration;

use swab_common::proto::{CellState, Outcome, StoredResult};
use swab_tests::*;

/// An agent's spec, the cell enrolled in the store `c.db` under `dir`.
fn spec(dir: &std::path::Path, plant: &str, cell: &str, sites: &[String], swab_ms: u64) -> AgentSpec {
    enroll(&dir.join("c.db"), plant, cell);
    AgentSpec {
        plant: plant.into(),
        cell: cell.into(),
        sites: sites.to_vec(),
        state_dir: dir.join(format!("{plant}-{cell}")),
        swab_time: Duration::from_millis(swab_ms),
    }
}

fn per_task(results: &[StoredResult]) -> HashMap<String, Vec<&StoredResult>> {
    let mut m: HashMap<String, Vec<&StoredResult>> = HashMap::new();
    for r in results {
        m.entry(r.report.task_id.clone()).or_default().push(r);
    }
    m
}

/// 2 plants x 3 cells; every cell of a plant can reach every site of its plant.
async fn fleet(
    port: u16,
    dir: &std::path::Path,
    sites_per_plant: usize,
    swab_ms: u64,
) -> (Vec<Agent>, Vec<(String, Vec<String>)>) {
    let mut agents = Vec::new();
    let mut plants = Vec::new();
    for p in ["north", "south"] {
        let sites: Vec<String> = (0..sites_per_plant).map(|i| format!("{p}-s{i:02}")).collect();
        for c in ["c1", "c2", "c3"] {
            agents.push(Agent::start(port, &spec(dir, p, c, &sites, swab_ms)).await);
        }
        plants.push((p.to_string(), sites));
    }
    (agents, plants)
}

fn round_sites(plants: &[(String, Vec<String>)]) -> Vec<(String, Vec<swab_common::proto::Site>)> {
    plants.iter().map(|(p, s)| (p.clone(), s.iter().map(|x| site(x)).collect())).collect()
}

async fn with_bundle(client: &Client, n_agents: usize) {
    client.roll_out(&bundle(1, [[0.5, 0.1], [0.0, 0.8]], &signing_key())).await.expect("roll out v1");
    client
        .wait_status("all agents run bundle v1", STEP, |s| {
            s.cells
                .iter()
                .filter(|c| {
                    c.live
                        && c.last_status
                            .as_ref()
                            .and_then(|x| x.bundle.as_ref())
                            .is_some_and(|b| b.version == 1)
                })
                .count()
                == n_agents
        })
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn full_round_with_six_agents_stores_every_result_once() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let coord = Coordinator::start(port, &dir.path().join("c.db")).await;
    let (agents, plants) = fleet(port, dir.path(), 6, 50).await;
    let client = Client::connect(port).await;
    with_bundle(&client, 6).await;

    let r = client.dispatch("round1", round_sites(&plants)).await.expect("dispatch");
    assert_eq!(r.tasks, 12);
    let res = client.wait_results("round1", 12, Duration::from_secs(20)).await;
    // Let retried deliveries arrive: the outbox retries every 300 ms until acked.
    tokio::time::sleep(Duration::from_millis(800)).await;
    let res2 = client.results(Some("round1")).await.unwrap();
    assert_eq!(res2.results.len(), 12, "every result stored exactly once");
    let by_task = per_task(&res.results);
    assert_eq!(by_task.len(), 12);
    for r in &res.results {
        assert_eq!(r.report.outcome, Outcome::Complete);
        assert_eq!(r.report.bundle_version, Some(1));
        assert!(!r.superseded);
        assert!(r.report.site_id.starts_with(&r.report.plant), "site dispatched within its own plant");
    }
    // Load balancing: 6 tasks per plant over 3 cells. Tolerance: each cell gets at least one task — the
    // least-loaded choice with open-attempt counts spreads them, but queue lengths move while it dispatches.
    let mut per_cell: HashMap<(String, String), usize> = HashMap::new();
    for r in &res.results {
        *per_cell.entry((r.report.plant.clone(), r.report.cell.clone())).or_default() += 1;
    }
    assert_eq!(per_cell.len(), 6, "every cell took part: {per_cell:?}");
    let executed: usize = agents.iter().map(|a| a.executed.load(Ordering::SeqCst)).sum();
    assert_eq!(executed, 12, "no swab executed twice");
    // Outboxes drain once acked.
    client
        .wait_status("outboxes empty", STEP, |s| {
            s.cells.iter().all(|c| c.last_status.as_ref().is_some_and(|x| x.outbox_len == 0))
        })
        .await;
    for a in agents {
        a.stop().await;
    }
    coord.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn killed_agent_in_flight_swab_is_incomplete_and_unstarted_tasks_move() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let coord = Coordinator::start(port, &dir.path().join("c.db")).await;
    let (mut agents, plants) = fleet(port, dir.path(), 6, 400).await;
    let client = Client::connect(port).await;
    with_bundle(&client, 6).await;
    client.dispatch("round1", round_sites(&plants)).await.expect("dispatch");

    // Wait until north/c1 is mid-swab, then kill it.
    client
        .wait_status("north/c1 busy", STEP, |s| {
            s.cells.iter().any(|c| {
                c.cell == "c1"
                    && c.plant == "north"
                    && matches!(c.last_status.as_ref().map(|x| &x.state), Some(CellState::Busy { .. }))
            })
        })
        .await;
    let victim = agents.remove(0);
    assert_eq!(victim.cell, "c1");
    victim.kill().await;

    // The other cells take the unstarted tasks: 12 tasks, all complete except the one cut short.
    let res = client.wait_results("round1", 11, Duration::from_secs(25)).await;
    let by_task = per_task(&res.results);
    assert_eq!(by_task.len(), 11, "one task waits for its incomplete report: {:?}", by_task.keys());

    // Restart the killed agent: it reports its interrupted swab incomplete and redoes nothing.
    let revived = Agent::start(port, &spec(dir.path(), "north", "c1", &plants[0].1, 400)).await;
    let res = client.wait_results("round1", 12, Duration::from_secs(15)).await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    let res = {
        let again = client.results(Some("round1")).await.unwrap();
        assert_eq!(again.results.len(), res.results.len());
        again
    };
    let by_task = per_task(&res.results);
    assert_eq!(by_task.len(), 12, "every task has a result");
    let incomplete: Vec<_> =
        res.results.iter().filter(|r| matches!(r.report.outcome, Outcome::Incomplete { .. })).collect();
    assert_eq!(incomplete.len(), 1, "exactly the in-flight swab is incomplete");
    assert_eq!(incomplete[0].report.cell, "c1");
    assert!(
        matches!(&incomplete[0].report.outcome, Outcome::Incomplete { reason } if reason.contains("in flight"))
    );
    assert_eq!(by_task[&incomplete[0].report.task_id].len(), 1, "the interrupted swab was not redone");
    assert_eq!(revived.executed.load(Ordering::SeqCst), 0, "the revived agent's queue was reconciled away");
    assert_eq!(res.results.iter().filter(|r| r.superseded).count(), 0);

    // The manager decides: a done task cannot be retried (nothing changes), the incomplete one can.
    let cut_short = incomplete[0].report.task_id.clone();
    let done = res.results.iter().find(|r| r.report.task_id != cut_short).unwrap().report.task_id.clone();
    let refused = client.retry(None, &[cut_short.clone(), done.clone()]).await.unwrap_err();
    assert!(refused.contains(&done) && refused.contains("not incomplete"), "{refused}");
    assert!(client.retry(None, &["no-such-task".into()]).await.unwrap_err().contains("no-such-task"));
    assert_eq!(client.retry(Some("round1"), &[]).await.unwrap(), vec![cut_short.clone()]);
    let res = client.wait_results("round1", 13, Duration::from_secs(15)).await;
    let attempts = &per_task(&res.results)[&cut_short];
    assert_eq!(attempts.len(), 2, "the incomplete attempt stays on record beside the retry: {attempts:?}");
    assert!(attempts.iter().any(|r| matches!(r.report.outcome, Outcome::Complete) && r.report.attempt > 0));
    assert!(client.retry(Some("round1"), &[]).await.unwrap().is_empty(), "nothing left to retry");
    revived.stop().await;
    for a in agents {
        a.stop().await;
    }
    coord.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn coordinator_restart_mid_round_loses_and_duplicates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    let (agents, plants) = fleet(port, dir.path(), 4, 300).await;
    let client = Client::connect(port).await;
    with_bundle(&client, 6).await;
    client.dispatch("round1", round_sites(&plants)).await.expect("dispatch");
    // Every task accepted (no pending), then the coordinator goes away mid-round.
    client
        .wait_status("all accepted", STEP, |s| {
            s.pending_tasks == 0 && s.cells.iter().map(|c| c.open_attempts).sum::<usize>() > 0
        })
        .await;
    coord.stop().await;
    drop(client);

    // Agents keep swabbing; results wait in their outboxes.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let coord = Coordinator::start(port, &db).await;
    let client = Client::connect(port).await;
    let res = client.wait_results("round1", 8, Duration::from_secs(20)).await;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let res2 = client.results(Some("round1")).await.unwrap();
    assert_eq!(res2.results.len(), 8, "none lost, none duplicated");
    assert_eq!(per_task(&res.results).len(), 8);
    assert!(res2.results.iter().all(|r| r.report.outcome == Outcome::Complete && !r.superseded));
    let executed: usize = agents.iter().map(|a| a.executed.load(Ordering::SeqCst)).sum();
    assert_eq!(executed, 8);
    for a in agents {
        a.stop().await;
    }
    coord.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn agent_offline_at_round_start_runs_its_queue_and_delivers_later() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let coord = Coordinator::start(port, &dir.path().join("c.db")).await;
    let client = Client::connect(port).await;
    // The only cell of plant "east" that reaches these sites.
    let sites: Vec<String> = (0..3).map(|i| format!("east-s{i}")).collect();
    let east = spec(dir.path(), "east", "solo", &sites, 200);
    let agent = Agent::start(port, &east).await;
    with_bundle(&client, 1).await;
    client.dispatch("round1", vec![("east".into(), sites.iter().map(|s| site(s)).collect())]).await.unwrap();
    client.wait_status("round1 accepted", STEP, |s| s.pending_tasks == 0).await;
    agent.stop().await; // offline with (most of) round 1 still queued on disk

    client.dispatch("round2", vec![("east".into(), sites.iter().map(|s| site(s)).collect())]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let waiting = client.status().await.unwrap();
    assert_eq!(
        waiting.pending_tasks + waiting.unassignable.len(),
        3,
        "round 2 waits: no capable cell is live"
    );
    assert!(
        waiting.unassignable.iter().all(|t| t.reason.contains("no live, unfaulted cell")),
        "{:?}",
        waiting.unassignable
    );

    let agent = Agent::start(port, &east).await;
    let r1 = client.wait_results("round1", 3, Duration::from_secs(15)).await;
    let r2 = client.wait_results("round2", 3, Duration::from_secs(15)).await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    let all = client.results(None).await.unwrap();
    assert_eq!(all.results.len(), 6, "each task of both rounds once");
    assert!(r1
        .results
        .iter()
        .chain(&r2.results)
        .all(|r| r.report.outcome == Outcome::Complete && r.report.cell == "solo"));
    agent.stop().await;
    coord.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_bundles_are_refused_by_every_agent_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let coord = Coordinator::start(port, &dir.path().join("c.db")).await;
    let (agents, _plants) = fleet(port, dir.path(), 2, 50).await;
    let client = Client::connect(port).await;
    with_bundle(&client, 6).await;
    let key = signing_key();

    let mut tampered = bundle(2, [[0.5, 0.1], [0.0, 0.8]], &key);
    tampered.payload = tampered.payload.replace("0.8", "0.7");
    let mut unsigned = bundle(3, [[0.5, 0.1], [0.0, 0.8]], &key);
    unsigned.signature = None;
    let unstable = {
        let text = serde_json::to_string(&TestModel { a: [[1.3, 0.0], [0.0, 0.5]] }).unwrap();
        let spec = swab_common::bundle::BundleSpec {
            tool_type: TOOL.into(),
            version: 5,
            created_unix_s: now_s() - 10,
            expires_unix_s: now_s() + 3600,
        };
        let mut b = swab_common::bundle::SignedBundle::from_payload_text(text, "test-model/1", &spec, "");
        b.sign(&key);
        b
    };
    let foreign = bundle(6, [[0.5, 0.1], [0.0, 0.8]], &ed25519_dalek::SigningKey::from_bytes(&[9; 32]));

    // The coordinator stores what the manager publishes (no publish key configured here): agents are the gate.
    let cases: Vec<(&str, swab_common::bundle::SignedBundle)> = vec![
        ("digest mismatch", tampered),
        ("unsigned", unsigned),
        ("unstable", unstable),
        ("signed by key", foreign),
    ];
    for (needle, b) in cases {
        let envelope = serde_json::to_value(&b).unwrap();
        client.bundles(swab_common::proto::BundleCommand::Publish { envelope }).await.expect("publish");
        let v = b.manifest.version;
        client
            .bundles(swab_common::proto::BundleCommand::Promote { tool_type: TOOL.into(), version: v })
            .await
            .expect("promote");
        let s = client
            .wait_status(needle, STEP, |s| {
                s.cells.iter().filter(|c| c.live).all(|c| {
                    let st = c.last_status.as_ref().unwrap();
                    st.bundle.as_ref().is_some_and(|b| b.version == 1)
                        && st
                            .bundle_refusal
                            .as_ref()
                            .is_some_and(|r| r.version == Some(v) && r.reason.contains(needle))
                })
            })
            .await;
        assert_eq!(s.cells.iter().filter(|c| c.live).count(), 6);
    }

    // A stale bundle: a valid v7 is accepted, then a properly signed v1-numbered one is refused.
    client.roll_out(&bundle(7, [[0.4, 0.0], [0.0, 0.4]], &key)).await.unwrap();
    client
        .wait_status("v7 everywhere", STEP, |s| {
            s.cells
                .iter()
                .filter(|c| c.live)
                .all(|c| c.last_status.as_ref().unwrap().bundle.as_ref().is_some_and(|b| b.version == 7))
        })
        .await;
    // Rollback goes to the last bundle cells actually ran (v1; v2-v6 were refused) and re-issues its payload
    // as v8 (agents never accept lower versions).
    client
        .bundles(swab_common::proto::BundleCommand::Rollback { tool_type: TOOL.into() })
        .await
        .expect("rollback");
    client
        .wait_status("rolled back as v8", STEP, |s| {
            s.cells
                .iter()
                .filter(|c| c.live)
                .all(|c| c.last_status.as_ref().unwrap().bundle.as_ref().is_some_and(|b| b.version == 8))
        })
        .await;
    // A correctly signed but stale bundle (version 4 < 8, a number still free in the store).
    let stale = bundle(4, [[0.4, 0.0], [0.0, 0.4]], &key);
    client.roll_out(&stale).await.expect("publish + promote stale");
    client
        .wait_status("stale refused", STEP, |s| {
            s.cells.iter().filter(|c| c.live).all(|c| {
                let st = c.last_status.as_ref().unwrap();
                st.bundle.as_ref().is_some_and(|b| b.version == 8)
                    && st.bundle_refusal.as_ref().is_some_and(|r| r.reason.contains("stale"))
            })
        })
        .await;
    for a in agents {
        a.stop().await;
    }
    coord.stop().await;
}

/// A bundle query from `plant/cell` (sealed with its identity) saying it holds `have`; the reply's bytes.
async fn ask_bundle(
    port: u16,
    (plant, cell): (&str, &str),
    have: Option<swab_common::proto::BundleRef>,
) -> Vec<u8> {
    use swab_common::proto::{self, BundleQuery, SealContext, Sealer, PROTO_VERSION};
    let session = within(
        STEP,
        "asker session",
        swab_coordinator::net::open_peer(&[], &[format!("tcp/127.0.0.1:{port}")]),
    )
    .await
    .expect("asker session");
    let key = proto::bundle_current_key(TOOL);
    let query =
        proto::encode(&BundleQuery { proto: PROTO_VERSION, plant: plant.into(), cell: cell.into(), have });
    let seal = Sealer::new(cell_identity(plant, cell))
        .seal(SealContext::Query(&key), &query, swab_agent::fleet::now_ms())
        .0;
    let replies =
        within(STEP, "bundle query", session.get(&key).payload(query).attachment(seal).timeout(STEP))
            .await
            .expect("query");
    let reply = within(STEP, "bundle reply", replies.recv_async()).await.expect("a reply");
    let bytes = reply.result().expect("an answer, not an error").payload().to_bytes().into_owned();
    within(STEP, "close", session.close()).await.expect("close");
    bytes
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_cell_that_holds_the_current_bundle_is_told_so_instead_of_sent_it_again() {
    use swab_common::bundle::SignedBundle;
    use swab_common::proto::{self, BundleRef, BundleUnchanged};
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    enroll(&db, "north", "c1");
    let client = Client::connect(port).await;
    let v1 = bundle(1, [[0.5, 0.1], [0.0, 0.8]], &signing_key());
    client.roll_out(&v1).await.expect("roll out v1");
    let held =
        BundleRef { tool_type: TOOL.into(), version: 1, payload_sha256: v1.manifest.payload_sha256.clone() };

    // Holding v1: a hundred bytes saying so, not the envelope.
    let reply = ask_bundle(port, ("north", "c1"), Some(held.clone())).await;
    let unchanged = proto::decode::<BundleUnchanged>(&reply).expect("BundleUnchanged");
    assert!(unchanged.confirms(Some(&held)), "{unchanged:?}");
    assert!(reply.len() < 300, "{} bytes", reply.len());

    // Holding nothing, or v1's version with another payload: the envelope itself.
    let mut other = held.clone();
    other.payload_sha256 = "0".repeat(64);
    for have in [None, Some(other)] {
        let reply = ask_bundle(port, ("north", "c1"), have.clone()).await;
        assert!(proto::decode::<BundleUnchanged>(&reply).is_err(), "have {have:?}");
        let served = SignedBundle::from_json(&reply).expect("the envelope");
        assert_eq!(served.manifest, v1.manifest, "have {have:?}");
    }
    coord.stop().await;
}
