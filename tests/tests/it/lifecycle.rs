//! The task lifecycle: a stale offer is confirmed with the coordinator before it starts (a paused cell
//! never swabs a task redone elsewhere), a task no live cell can take becomes unassignable with its reason
//! instead of being offered forever, and a big round for a plant without cells sits idle.

use std::sync::atomic::Ordering;
use std::time::Duration;

use swab_agent::fleet::durable::{result_for, DurableState};
use swab_agent::fleet::now_ms;
use swab_common::proto::{
    DispatchRoundRequest, Outcome, PlantSelection, ResultMetrics, RoundCommand, SiteSelection, PROTO_VERSION,
};
use swab_coordinator::Store;
use swab_tests::{free_port, site, Agent, AgentSpec, Client, Coordinator, STEP, TOOL};

/// An agent's spec, the cell enrolled in the store `c.db` under `dir`.
fn spec(dir: &std::path::Path, plant: &str, cell: &str, sites: &[&str]) -> AgentSpec {
    swab_tests::enroll(&dir.join("c.db"), plant, cell);
    AgentSpec {
        plant: plant.into(),
        cell: cell.into(),
        sites: sites.iter().map(|s| s.to_string()).collect(),
        state_dir: dir.join(format!("{plant}-{cell}")),
        swab_time: Duration::from_millis(200),
    }
}

/// What a pause (SIGSTOP) leaves behind: cell c1 holds attempt 0 of a task, accepted a minute ago; the
/// coordinator meanwhile took it back (c1 went silent), gave it to c2 and stored c2's complete result.
/// c1 comes back while the coordinator is unreachable, then the coordinator returns: c1 must never start
/// attempt 0 (before, it ran its queue at once, swabbing the site a second time).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stale_offer_whose_task_was_redone_elsewhere_is_never_started() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.db");
    let c1 = spec(dir.path(), "p", "c1", &["s1"]);
    {
        let mut store = Store::open(&db).unwrap();
        store.upsert_site("p", &site("s1")).unwrap();
        let plan = swab_common::plan::ZigzagSpec::default();
        store.create_round("r1", "{}", &[("p".into(), site("s1"))], TOOL, 8.0, &plan, None, 0).unwrap();
        let mut pending = store.pending_tasks().unwrap().remove(0);
        let first = pending.assignment("c1");
        store.record_offer(&first, now_ms() - 60_000).unwrap();
        store.record_accepted(&first.idempotency_key).unwrap();
        assert!(store.supersede(&first.idempotency_key).unwrap(), "c1's silence took the attempt back");
        pending.next_attempt = 1;
        let redo = pending.assignment("c2");
        store.record_offer(&redo, now_ms() - 30_000).unwrap();
        store.record_accepted(&redo.idempotency_key).unwrap();
        let metrics = ResultMetrics {
            coverage_pct: 95.0,
            force_rmse_n: 0.5,
            centroid_error_mm: 2.0,
            fuzzy_en: 0.3,
            duration_s: 1.0,
        };
        let report = result_for(&redo, Some(1), 2, Some(1), Some(metrics), Outcome::Complete);
        assert!(store.ingest_result(&report, now_ms()).unwrap(), "c2's result stored");

        let mut queue = DurableState::open(&c1.state_dir, now_ms()).unwrap();
        queue.enqueue(first, now_ms() - 60_000).unwrap();
    }

    let port = free_port();
    // The coordinator unreachable: the start's reconcile gets no answer.
    let agent = Agent::start(port, &c1).await;
    tokio::time::sleep(Duration::from_millis(2500)).await;
    assert_eq!(agent.executed.load(Ordering::SeqCst), 0, "a stale offer waits for the coordinator's word");

    let coord = Coordinator::start(port, &db).await;
    let client = Client::connect(port).await;
    client
        .wait_status("c1's queue reconciled", STEP, |s| {
            s.cells
                .iter()
                .any(|c| c.cell == "c1" && c.last_status.as_ref().is_some_and(|st| st.queue_len == 0))
        })
        .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(agent.executed.load(Ordering::SeqCst), 0, "the superseded attempt never started");
    let results = client.results(Some("r1")).await.unwrap().results;
    assert_eq!(results.len(), 1, "only c2's swab: {results:?}");
    assert_eq!(results[0].report.cell, "c2");
    agent.stop().await;
    coord.stop().await;
}

/// `min_bundle_version: 99` while every cell runs v1: after the first pass the task is unassignable with
/// the cells' refusals as its reason, and no further attempt is made until the fleet changes (before:
/// one attempt per cell per dispatch pass, 2,247 rows in 8 minutes).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_task_no_cell_can_take_is_unassignable_not_offered_forever() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    let client = Client::connect(port).await;
    let mut agents = Vec::new();
    for cell in ["c1", "c2"] {
        agents.push(Agent::start(port, &spec(dir.path(), "p", cell, &["s1", "s2"])).await);
    }
    let v1 = swab_tests::bundle(1, [[0.5, 0.0], [0.0, 0.5]], &swab_tests::signing_key());
    client.roll_out(&v1).await.unwrap();
    client
        .wait_status("both cells on v1", STEP, |s| {
            s.cells.iter().filter(|c| c.last_status.as_ref().is_some_and(|st| st.bundle.is_some())).count()
                == 2
        })
        .await;
    let req = DispatchRoundRequest {
        proto: PROTO_VERSION,
        round_id: Some("r99".into()),
        plants: vec![PlantSelection {
            plant: "p".into(),
            selection: SiteSelection::Sites { sites: vec![site("s1"), site("s2")] },
        }],
        tool_type: TOOL.into(),
        target_force_n: 8.0,
        plan: swab_common::plan::ZigzagSpec::default(),
        min_bundle_version: Some(99),
    };
    client.dispatch_request(&req).await.unwrap();
    let status = client.wait_status("both tasks unassignable", STEP, |s| s.unassignable.len() == 2).await;
    assert!(
        status.unassignable.iter().all(|t| t.reason.contains("BundleMissing") && t.reason.contains("c1")),
        "the reason names the cells' refusals: {:?}",
        status.unassignable
    );
    // A fleet change seen just before the dispatch (the bundles reaching the cells) may offer them once
    // more (at most one reopen a second); after that, twenty dispatch passes (200 ms each) with nothing
    // changing in the fleet add no attempt.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let settled = Store::open(&db).unwrap().count_attempts().unwrap();
    assert!(settled <= 2 * 2 * 2, "at most two offers per task and cell: {settled} attempt rows");
    tokio::time::sleep(Duration::from_secs(4)).await;
    let attempts = Store::open(&db).unwrap().count_attempts().unwrap();
    assert_eq!(attempts, settled, "no offer while the fleet does not change");
    let status = client.status().await.unwrap();
    assert_eq!((status.pending_tasks, status.unassignable.len()), (0, 2));

    // The fleet changes (a cell joins): offered again once, then unassignable again.
    agents.push(Agent::start(port, &spec(dir.path(), "p", "c3", &["s1", "s2"])).await);
    client
        .wait_status("c3 reports v1", STEP, |s| {
            s.cells
                .iter()
                .any(|c| c.cell == "c3" && c.last_status.as_ref().is_some_and(|st| st.bundle.is_some()))
        })
        .await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    let after = Store::open(&db).unwrap().count_attempts().unwrap();
    assert!(after > attempts, "the fleet change offered the tasks again");
    assert!(after <= attempts + 3 * 2 * 3, "a bounded number of offers after a change: {after}");
    let status = client.status().await.unwrap();
    assert_eq!(status.unassignable.len(), 2, "still nobody can take them");
    assert!(agents.iter().all(|a| a.executed.load(Ordering::SeqCst) == 0));
    for a in agents {
        a.stop().await;
    }
    coord.stop().await;
}

/// A big round (the largest the default limit allows) for a plant with no cells: accepted, and after one
/// dispatch pass every task is unassignable, so the dispatcher has nothing left to offer (before, every
/// 250 ms pass re-read and re-tried all of them: 18 % of a core for 3,000 sites). A 3,000-site round is
/// refused whole by `max_round_tasks`.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_big_round_for_a_plant_without_cells_goes_idle_and_an_oversized_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    let client = Client::connect(port).await;
    let sites = |n: usize| (0..n).map(|i| site(&format!("empty-s{i:04}"))).collect::<Vec<_>>();
    let refused = client.dispatch("huge", vec![("empty".into(), sites(3000))]).await.unwrap_err();
    assert!(refused.contains("max_round_tasks"), "{refused}");
    client.dispatch("big", vec![("empty".into(), sites(500))]).await.expect("500 sites accepted");
    let status = client.wait_status("every task unassignable", STEP, |s| s.pending_tasks == 0).await;
    assert_eq!(status.assigned_tasks, 0);
    assert_eq!(status.unassignable.len(), 50, "the status lists the oldest 50");
    assert!(status.unassignable[0].reason.contains("no live, unfaulted cell of plant empty"));
    assert_eq!(Store::open(&db).unwrap().count_attempts().unwrap(), 0, "nothing was offered");

    // The manager cancels it: every task ends cancelled, the reason recorded; a second cancel is refused.
    let reason = "plant empty has no cells commissioned yet";
    let cancelled = client
        .rounds(RoundCommand::Cancel { round_id: "big".into(), reason: reason.into() })
        .await
        .expect("cancel");
    let round = &cancelled.rounds[0];
    assert_eq!((round.round_id.as_str(), round.tasks), ("big", 500));
    assert_eq!(round.states.get("cancelled"), Some(&500), "{:?}", round.states);
    assert_eq!(round.cancelled.as_ref().map(|c| c.reason.as_str()), Some(reason));
    let again = client.rounds(RoundCommand::Cancel { round_id: "big".into(), reason: "again".into() }).await;
    assert!(again.unwrap_err().contains("already cancelled"));
    let unknown = client.rounds(RoundCommand::Show { round_id: "nope".into() }).await.unwrap_err();
    assert!(unknown.contains("no round nope"), "{unknown}");
    let listed = client.rounds(RoundCommand::List).await.unwrap().rounds;
    assert_eq!(
        listed.iter().map(|r| r.round_id.as_str()).collect::<Vec<_>>(),
        ["big"],
        "the refused round left nothing"
    );
    let status = client.status().await.unwrap();
    assert!(status.unassignable.is_empty() && status.pending_tasks == 0, "nothing left to offer");
    coord.stop().await;
}

/// Cancelling a round while its tasks sit queued on a cell: the queued attempts are dropped by the cell
/// (it confirms stale offers before starting them) and end cancelled; the swab running when the cancel came
/// finishes and its result is stored.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_cancelled_round_is_withdrawn_from_the_cells_and_its_running_swab_is_stored() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let coord = Coordinator::start(port, &dir.path().join("c.db")).await;
    let client = Client::connect(port).await;
    let sites = ["s1", "s2", "s3", "s4"];
    let mut solo = spec(dir.path(), "p", "solo", &sites);
    solo.swab_time = Duration::from_millis(1500);
    let agent = Agent::start(port, &solo).await;
    let v1 = swab_tests::bundle(1, [[0.5, 0.0], [0.0, 0.5]], &swab_tests::signing_key());
    client.roll_out(&v1).await.unwrap();
    client
        .wait_status("the cell on v1", STEP, |s| {
            s.cells.iter().any(|c| c.last_status.as_ref().is_some_and(|st| st.bundle.is_some()))
        })
        .await;
    client.dispatch("r1", vec![("p".into(), sites.iter().map(|s| site(s)).collect())]).await.unwrap();
    client
        .wait_status("a swab running, the rest queued", STEP, |s| {
            s.cells.iter().any(|c| {
                c.last_status.as_ref().is_some_and(|st| {
                    matches!(st.state, swab_common::proto::CellState::Busy { .. }) && st.queue_len == 4
                })
            })
        })
        .await;
    let r = client
        .rounds(RoundCommand::Cancel { round_id: "r1".into(), reason: "line 1 stopped for repair".into() })
        .await
        .unwrap();
    assert_eq!(
        r.rounds[0].states.get("cancelled"),
        Some(&3),
        "the three unstarted tasks: {:?}",
        r.rounds[0].states
    );
    client
        .wait_status("the cell's queue withdrawn", STEP, |s| {
            s.cells.iter().any(|c| c.last_status.as_ref().is_some_and(|st| st.queue_len == 0))
        })
        .await;
    let results = client.wait_results("r1", 1, STEP).await.results;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    assert_eq!(results.len(), 1, "only the swab running at the cancel: {results:?}");
    assert_eq!(results[0].report.outcome, Outcome::Complete);
    assert_eq!(agent.executed.load(Ordering::SeqCst), 1, "no cancelled task was swabbed");
    let shown = client.rounds(RoundCommand::Show { round_id: "r1".into() }).await.unwrap();
    assert_eq!(shown.rounds[0].states.get("done"), Some(&1));
    assert_eq!(shown.rounds[0].states.get("cancelled"), Some(&3));
    agent.stop().await;
    coord.stop().await;
}

/// A coordinator outage during which c1's queued, unstarted attempt is redone by c2: when the coordinator
/// answers again, c1 drops the attempt at once, while it still swabs the task before it (before, the queue
/// was reconciled only at start and before each swab, so the stale attempt sat in c1's queue and status for
/// the whole swab).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_queued_offer_redone_elsewhere_during_an_outage_is_dropped_on_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    let client = Client::connect(port).await;
    let mut c1 = spec(dir.path(), "p", "c1", &["s1", "s2"]);
    c1.swab_time = Duration::from_secs(8);
    let agent = Agent::start(port, &c1).await;
    let v1 = swab_tests::bundle(1, [[0.5, 0.0], [0.0, 0.5]], &swab_tests::signing_key());
    client.roll_out(&v1).await.unwrap();
    client
        .wait_status("the cell on v1", STEP, |s| {
            s.cells.iter().any(|c| c.last_status.as_ref().is_some_and(|st| st.bundle.is_some()))
        })
        .await;
    client.dispatch("r1", vec![("p".into(), vec![site("s1"), site("s2")])]).await.unwrap();
    let busy = |s: &swab_common::proto::FleetStatus| {
        s.cells.iter().find_map(|c| match c.last_status.as_ref().map(|st| (&st.state, st.queue_len)) {
            Some((swab_common::proto::CellState::Busy { task }, n)) => Some((task.task_id.clone(), n)),
            _ => None,
        })
    };
    let before =
        client.wait_status("one swab running, one queued", STEP, |s| busy(s).is_some_and(|b| b.1 == 2)).await;
    let (running, queued_len) = busy(&before).unwrap();
    let queued = if running == "r1-0000" { "r1-0001" } else { "r1-0000" };
    client.session.close().await.unwrap();
    coord.stop().await;

    // During the outage the coordinator's store gives the queued task to c2, whose result is stored.
    {
        let mut store = Store::open(&db).unwrap();
        assert!(store.supersede(&swab_common::proto::idempotency_key(queued, 0)).unwrap());
        let pending = store.pending_tasks().unwrap().into_iter().find(|t| t.task_id == queued).unwrap();
        let redo = pending.assignment("c2");
        store.record_offer(&redo, now_ms()).unwrap();
        store.record_accepted(&redo.idempotency_key).unwrap();
        let metrics = ResultMetrics {
            coverage_pct: 95.0,
            force_rmse_n: 0.5,
            centroid_error_mm: 2.0,
            fuzzy_en: 0.3,
            duration_s: 1.0,
        };
        let report = result_for(&redo, Some(now_ms()), now_ms(), Some(1), Some(metrics), Outcome::Complete);
        assert!(store.ingest_result(&report, now_ms()).unwrap(), "c2's result stored");
    }
    let coord = Coordinator::start(port, &db).await;
    let client = Client::connect(port).await;
    let after = client
        .wait_status("c1 dropped the stale attempt while still swabbing", STEP, |s| {
            busy(s).is_some_and(|(t, n)| t == running && n == queued_len - 1)
        })
        .await;
    assert_eq!(
        agent.executed.load(Ordering::SeqCst),
        0,
        "dropped on reconnect, not when the swab ended: {after:?}"
    );
    let results = client.wait_results("r1", 2, Duration::from_secs(20)).await.results;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(agent.executed.load(Ordering::SeqCst), 1, "c1 never swabbed the task c2 redid");
    let by: std::collections::BTreeMap<_, _> =
        results.iter().map(|r| (r.report.task_id.clone(), r.report.cell.clone())).collect();
    assert_eq!(by.get(queued).map(String::as_str), Some("c2"), "{by:?}");
    assert_eq!(by.get(&running).map(String::as_str), Some("c1"), "{by:?}");
    agent.stop().await;
    coord.stop().await;
}

/// With a site map (`[sites]`), a round naming a site its plant does not have, or a plant without a map,
/// is refused whole, naming the site; a round within the map is dispatched.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_round_naming_a_site_unknown_to_the_plant_is_refused_whole() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let mut cfg = Coordinator::config();
    let map = [("p".to_string(), ["s1", "s2"].into_iter().map(String::from).collect())].into();
    cfg.sites = swab_coordinator::SiteRegistry::new(map);
    let coord = Coordinator::start_with(port, &db, cfg).await;
    let client = Client::connect(port).await;
    let typo = client.dispatch("r-typo", vec![("p".into(), vec![site("s1"), site("s3")])]).await;
    assert!(typo.as_ref().is_err_and(|e| e.contains("site s3 is unknown to plant p")), "{typo:?}");
    let other = client.dispatch("r-other", vec![("q".into(), vec![site("s1")])]).await;
    assert!(other.as_ref().is_err_and(|e| e.contains("plant q has no site map")), "{other:?}");
    let listed = client.rounds(RoundCommand::List).await.unwrap();
    assert!(listed.rounds.is_empty(), "a refused round was stored: {listed:?}");
    let ok = client.dispatch("r-ok", vec![("p".into(), vec![site("s1"), site("s2")])]).await.unwrap();
    assert_eq!(ok.tasks, 2);
    coord.stop().await;
}
