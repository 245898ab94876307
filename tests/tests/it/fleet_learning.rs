//! Fleet learning over the wire: simulated cells running real SA-KLQR swabs publish their EDMD statistics,
//! the coordinator merges them, refits, signs and sends the new bundle to one canary cell only, and decides
//! from the canary's results — promotion to every cell, or rollback by re-issuing the old payload.

use std::time::Duration;

use swab_agent::cell::safety::SafetyConfig;
use swab_agent::cell::swab::SwabConfig;
use swab_agent::fleet::executor::CellExecutor;
use swab_agent::fleet::{self, Shutdown};
use swab_agent::identify::{identify, IdentifyConfig};
use swab_agent::sim::SimCellRig;
use swab_agent::sim::SimConfig;
use swab_common::bundle::{BundleSpec, SignedBundle};
use swab_common::models::CellModelSet;
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    DispatchRoundRequest, FleetStatus, Outcome, PlantSelection, SiteSelection, StoredResult, PROTO_VERSION,
};
use swab_coordinator::learning::LearningConfig;
use swab_coordinator::{net, CoordinatorConfig};
use swab_tests::{
    agent_config, enroll, free_port, now_s, signing_key, site, within, Client, Coordinator, STEP, TOOL,
};
use tokio::sync::watch;

const PLANT: &str = "plant-a";
const CELLS: [&str; 3] = ["cell-1", "cell-2", "cell-3"];

fn bundle_version(s: &FleetStatus, cell: &str) -> Option<u64> {
    s.cells
        .iter()
        .find(|c| c.cell == cell)
        .and_then(|c| c.last_status.as_ref())
        .and_then(|st| st.bundle.as_ref())
        .map(|b| b.version)
}

async fn dispatch(client: &Client, round: &str, sites: &[String]) {
    let req = DispatchRoundRequest {
        proto: PROTO_VERSION,
        round_id: Some(round.into()),
        plants: vec![PlantSelection {
            plant: PLANT.into(),
            selection: SiteSelection::Sites { sites: sites.iter().map(|s| site(s)).collect() },
        }],
        tool_type: TOOL.into(),
        target_force_n: 10.0,
        plan: ZigzagSpec::pulling(),
        min_bundle_version: None,
    };
    let api = swab_coordinator::client::ApiClient::new(client.session.clone(), Duration::from_secs(5))
        .with_operator(swab_tests::operator_key());
    let r = within(STEP, "dispatch", api.dispatch(&req)).await.expect("dispatched");
    assert_eq!(r.tasks, sites.len());
}

#[tokio::test(flavor = "multi_thread")]
async fn a_refit_from_the_cells_statistics_goes_to_one_canary_and_is_decided_from_its_results() {
    // RUST_LOG=swab_coordinator=debug shows each refit's decision.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_test_writer()
        .try_init();
    let dir = tempfile::tempdir().unwrap();
    let sim = SimConfig::default();
    let models: CellModelSet = {
        let sim = sim.clone();
        let ident = tokio::task::spawn_blocking(move || identify(&sim, &IdentifyConfig::default()));
        within(Duration::from_secs(120), "identify", ident).await.unwrap().expect("identified").models
    };

    let port = free_port();
    let session =
        within(STEP, "coordinator session", net::open_peer(&[format!("tcp/127.0.0.1:{port}")], &[]))
            .await
            .unwrap();
    let mut learning = LearningConfig::default();
    // A 10 x 10 cm swab has ~20k transitions in contact: refit once two or three swabs are pooled. (A refit
    // on much less data is worse on held-out swabs and refused by the gate: measured with 3 x 3 cm swabs,
    // 2233 transitions gave a held-out residual of 8.8 N^2 against the current model's 0.061.)
    learning.refit_after_samples = 30_000;
    learning.canary_results = 2;
    let mut cfg = CoordinatorConfig::default();
    cfg.dispatch_period = Duration::from_millis(200);
    cfg.liveness_grace = Duration::from_secs(1);
    cfg.signing_key = Some(signing_key());
    cfg.publish_key = Some(signing_key().verifying_key());
    cfg.learning = learning;
    let coordinator = Coordinator::start_on(session, &dir.path().join("c.db"), cfg).await;

    let sites: Vec<String> = (1..=6).map(|i| format!("s{i}")).collect();
    let mut agents = Vec::new();
    for cell in CELLS {
        let session = within(STEP, "agent session", net::open_peer(&[], &[format!("tcp/127.0.0.1:{port}")]))
            .await
            .unwrap();
        enroll(&dir.path().join("c.db"), PLANT, cell);
        let acfg = agent_config(PLANT, cell, sites.clone(), dir.path().join(cell));
        let rig = SimCellRig::new(sim.clone(), cell).unwrap();
        let exec = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default()).unwrap();
        let (stop, rx) = watch::channel(Shutdown::Run);
        let handle = tokio::spawn(fleet::run::<CellModelSet, _>(session.clone(), acfg, exec, rx));
        agents.push((stop, handle, session));
    }
    let client = Client::connect(port).await;
    let spec = BundleSpec {
        tool_type: TOOL.into(),
        version: 1,
        created_unix_s: now_s() - 10,
        expires_unix_s: now_s() + 3600,
    };
    client.roll_out(&SignedBundle::create(&models, &spec, &signing_key()).unwrap()).await.unwrap();
    client
        .wait_status("every cell on v1", Duration::from_secs(30), |s| {
            CELLS.iter().all(|c| bundle_version(s, c) == Some(1))
        })
        .await;

    // Round 1: the statistics of its swabs trigger a refit and a canary on one cell.
    let v2 = |s: &FleetStatus| s.rollouts.iter().find(|r| r.version == 2).cloned();
    dispatch(&client, "learn-1", &sites).await;
    let s = client
        .wait_status("a canary", Duration::from_secs(120), |s| {
            v2(s).is_some_and(|r| {
                r.state != "canary" || bundle_version(s, &r.canary.cell).is_some_and(|v| v >= 2)
            })
        })
        .await;
    let rollout = v2(&s).unwrap();
    assert_eq!((rollout.from_version, rollout.tool_type.as_str()), (1, TOOL), "{rollout:?}");
    if rollout.state == "canary" {
        for c in CELLS.iter().filter(|c| **c != rollout.canary.cell) {
            assert_eq!(bundle_version(&s, c), Some(1), "{c} took the canary's bundle: {s:?}");
        }
    }

    // Round 2 gives the canary its swabs on v2; the coordinator decides, and the decision reaches every
    // cell (a promotion is v2 itself; a rollback re-issues v1's payload as v3, since cells never go down).
    // Later refits may start further canaries meanwhile: this test follows v2's.
    client.wait_results("learn-1", sites.len(), Duration::from_secs(120)).await;
    dispatch(&client, "learn-2", &sites).await;
    let target = |r: &swab_common::proto::RolloutView| if r.state == "promoted" { 2 } else { 3 };
    let s = client
        .wait_status("the canary decided and rolled out", Duration::from_secs(120), |s| {
            v2(s).is_some_and(|r| {
                r.state != "canary"
                    && CELLS.iter().all(|c| bundle_version(s, c).is_some_and(|v| v >= target(&r)))
            })
        })
        .await;
    let decided = v2(&s).unwrap();

    // Before the decision only the canary ran v2. Either outcome is the protocol working: promoted after
    // `canary_results` complete canary swabs; or rolled back, after them on a regression or at once when a
    // canary swab was cut short (measured: a refit that saturates the roll in contact alignment, which the
    // one-step held-out gate cannot see; the canary cell faults and latches, as it must).
    let mut all: Vec<StoredResult> = client.results(Some("learn-1")).await.unwrap().results;
    all.extend(client.results(Some("learn-2")).await.unwrap().results);
    let on_v2: Vec<&StoredResult> = all.iter().filter(|r| r.report.bundle_version == Some(2)).collect();
    let by_canary = on_v2.iter().filter(|r| r.report.cell == rollout.canary.cell).count();
    let incomplete: Vec<&StoredResult> =
        all.iter().filter(|r| !matches!(r.report.outcome, Outcome::Complete)).collect();
    match decided.state.as_str() {
        "promoted" => {
            assert!(
                decided.canary_results >= 2,
                "promoted on {} canary swabs: {decided:?}",
                decided.canary_results
            );
            assert!(by_canary >= 2, "the canary ran {by_canary} swabs on v2: {on_v2:?}");
            // A later refit's canary (v3 and up) may be cut short; nothing on v1 or v2 is.
            assert!(
                incomplete.iter().all(|r| r.report.bundle_version.unwrap_or(0) > 2),
                "every swab on v1 and v2 complete: {incomplete:?}"
            );
        }
        "rolled_back" => {
            assert!(on_v2.iter().all(|r| r.report.cell == rollout.canary.cell), "{on_v2:?}");
            assert!(by_canary >= 1, "the canary ran v2: {on_v2:?}");
            if decided.canary_results < 2 {
                assert!(
                    decided.note.contains("incomplete"),
                    "rolled back early only on a cut-short swab: {decided:?}"
                );
            }
            assert!(
                incomplete
                    .iter()
                    .all(|r| r.report.cell == rollout.canary.cell && r.report.bundle_version == Some(2)),
                "only the canary's v2 swabs may be cut short: {incomplete:?}"
            );
        }
        other => panic!("unexpected rollout state {other}: {decided:?}"),
    }

    for (stop, handle, session) in agents {
        let _ = stop.send(Shutdown::Graceful);
        within(Duration::from_secs(30), "agent stop", handle).await.unwrap().unwrap();
        within(STEP, "agent close", session.close()).await.unwrap();
    }
    coordinator.stop().await;
}
