//! `swab-agent run` as a process on the simulated cell, stopped with SIGTERM while a swab is in flight: the
//! swab finishes (or, past the stop timeout, is retracted), its result is in the outbox, the unstarted
//! tasks stay queued and unstarted, and the process exits 0. The test plays the coordinator's part on the
//! assignment queryable only; no coordinator acknowledges, so the result must stay in the outbox.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use swab_agent::fleet::durable::QueueEntry;
use swab_common::bundle::{BundleSpec, SignedBundle};
use swab_common::proto::{
    self, idempotency_key, AssignDecision, AssignReply, AssignRequest, Channel, Outcome, ResultReport, Site,
    TaskAssignment, PROTO_VERSION,
};

use crate::common::ident;

pub(crate) const PLANT: &str = "plant-t";
pub(crate) const CELL: &str = "cell-1";
const TOOL: &str = "sponge-std";
const SITE: &str = "t-s01";
/// Bound on every wait of these tests.
pub(crate) const STEP: Duration = Duration::from_secs(60);

/// The state directory of an agent that holds the identified models as its bundle (as if switched in
/// before), and its settings file: the simulated cell, a peer connecting to `port` only.
fn agent_files(dir: &Path, port: u16, stop_timeout_ms: u64) -> PathBuf {
    agent_files_with(dir, port, stop_timeout_ms, None)
}

/// [`agent_files`] with the simulated cell's config file (`[hardware] sim_config`), e.g. scripted faults.
pub(crate) fn agent_files_with(dir: &Path, port: u16, stop_timeout_ms: u64, sim: Option<&Path>) -> PathBuf {
    let key = ed25519_dalek::SigningKey::from_bytes(&[9; 32]);
    let now = (swab_agent::fleet::now_ms() / 1000) as i64;
    let spec = BundleSpec {
        tool_type: TOOL.into(),
        version: 4,
        created_unix_s: now - 10,
        expires_unix_s: now + 3600,
    };
    let bundle = SignedBundle::create(&ident().models, &spec, &key).expect("bundle of the identified models");
    let state = dir.join("state");
    std::fs::create_dir_all(state.join("bundle")).unwrap();
    std::fs::write(state.join("bundle").join(format!("{TOOL}.json")), bundle.to_json()).unwrap();
    let pinned = dir.join("bundle-signing.pub");
    std::fs::write(&pinned, hex::encode(key.verifying_key().to_bytes())).unwrap();
    let identity = dir.join("cell.key");
    let cell_key = ed25519_dalek::SigningKey::from_bytes(&[8; 32]);
    std::fs::write(&identity, swab_common::bundle::signing_key_file_text(&cell_key)).unwrap();
    let identity = identity.display();
    let config = dir.join("swab-agent.toml");
    let toml = format!(
        r#"[agent]
plant = "{PLANT}"
cell = "{CELL}"
tool_type = "{TOOL}"
sites = ["{SITE}"]
state_dir = "{state}"
pinned_key = "{pinned}"
identity_key = "{identity}"

[zenoh]
mode = "peer"
connect = ["tcp/127.0.0.1:{port}"]
listen = []
multicast_scouting = false
gossip_scouting = false

[hardware]
mode = "sim"
{sim_config}

[timings]
status_period_ms = 200
reconcile_timeout_ms = 300
query_timeout_ms = 300
bundle_poll_ms = 60000
stop_timeout_ms = {stop_timeout_ms}
stop_flush_ms = 300

[log]
level = "info,zenoh=warn"
"#,
        state = state.display(),
        pinned = pinned.display(),
        sim_config = sim.map_or(String::new(), |p| format!("sim_config = {:?}", p.display().to_string())),
    );
    std::fs::write(&config, toml).unwrap();
    config
}

pub(crate) fn task(n: u32) -> TaskAssignment {
    let task_id = format!("r1-{n:04}");
    TaskAssignment {
        proto: PROTO_VERSION,
        idempotency_key: idempotency_key(&task_id, 0),
        task_id,
        attempt: 0,
        round_id: "r1".into(),
        plant: PLANT.into(),
        cell: CELL.into(),
        site: Site { id: SITE.into(), zone: 2, location: "line 1".into(), area_cm2: 100.0 },
        plan: swab_common::plan::ZigzagSpec::pulling(),
        target_force_n: 8.0,
        tool_type: TOOL.into(),
        min_bundle_version: None,
        offer_deadline_ms: None,
    }
}

/// The coordinator's side of one offer, sealed with the key the agent pins; `None` while the agent is not
/// there yet.
pub(crate) async fn offer(session: &zenoh::Session, t: &TaskAssignment) -> Option<AssignDecision> {
    let req = proto::encode(&AssignRequest { proto: PROTO_VERSION, task: t.clone() });
    let key = proto::cell_key(PLANT, CELL, Channel::Assign);
    let sealer = proto::Sealer::new(ed25519_dalek::SigningKey::from_bytes(&[9; 32]));
    let (seal, _) = sealer.seal(proto::SealContext::Query(&key), &req, swab_agent::fleet::now_ms());
    let replies =
        session.get(&key).attachment(seal).payload(req).timeout(Duration::from_millis(500)).await.ok()?;
    let reply = tokio::time::timeout(Duration::from_secs(2), replies.recv_async()).await.ok()?.ok()?;
    let bytes = reply.result().ok()?.payload().to_bytes().into_owned();
    proto::decode::<AssignReply>(&bytes).ok().map(|r| r.decision)
}

fn queue(state: &Path) -> Vec<QueueEntry> {
    let mut out: Vec<QueueEntry> = std::fs::read_dir(state.join("queue"))
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).collect::<Vec<_>>())
        .unwrap_or_default()
        .into_iter()
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .filter_map(|p| serde_json::from_slice(&std::fs::read(p).ok()?).ok())
        .collect();
    out.sort_by_key(|e| e.seq);
    out
}

pub(crate) fn outbox(state: &Path) -> Vec<ResultReport> {
    std::fs::read_dir(state.join("outbox"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .map(|p| serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap())
        .collect()
}

pub(crate) fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let deadline = Instant::now() + STEP;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("swab-agent did not exit within {STEP:?} of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The test's side of the fleet: a peer listening on loopback `port`, scouting off.
pub(crate) async fn listening_session(port: u16) -> zenoh::Session {
    let mut zc = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("listen/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
    ] {
        zc.insert_json5(k, &v).unwrap();
    }
    tokio::time::timeout(STEP, zenoh::open(zc)).await.expect("session in time").unwrap()
}

/// Offers `t` until the agent accepts it (it may not be up yet); fails on a refusal or past `deadline`.
pub(crate) async fn offer_until_accepted(session: &zenoh::Session, t: &TaskAssignment, deadline: Instant) {
    loop {
        match offer(session, t).await {
            Some(AssignDecision::Accepted { .. }) => return,
            Some(other) => panic!("{} refused: {other:?}", t.task_id),
            None => {
                assert!(Instant::now() < deadline, "the agent never answered an offer");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

/// Starts the agent, queues three swabs, sends SIGTERM once the first swab is in flight; returns the
/// exit status, the state directory and the agent's log.
async fn sigterm_mid_swab(dir: &Path, stop_timeout_ms: u64) -> (std::process::ExitStatus, PathBuf, String) {
    let port = swab_test_support::free_port();
    let session = listening_session(port).await;
    let config = agent_files(dir, port, stop_timeout_ms);
    let log_path = dir.join("agent.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_swab-agent"))
        .args(["run", "--config"])
        .arg(&config)
        .env_remove("RUST_LOG")
        .env_remove("NOTIFY_SOCKET")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .expect("swab-agent starts");
    let state = dir.join("state");

    let tasks: Vec<_> = (0..3).map(task).collect();
    let deadline = Instant::now() + STEP;
    for t in &tasks {
        offer_until_accepted(&session, t, deadline).await;
    }
    // The first swab in flight: its queue entry says started (written before the arm moves).
    let deadline = Instant::now() + STEP;
    while !queue(&state).iter().any(|e| e.started_at_ms.is_some()) {
        assert!(Instant::now() < deadline, "no swab started");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    // SAFETY: kill(2) on the child we spawned, by its pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0, "SIGTERM sent");
    let status = tokio::task::spawn_blocking(move || wait_exit(&mut child)).await.unwrap();
    let _ = tokio::time::timeout(STEP, session.close()).await;
    let log = std::fs::read_to_string(&log_path).unwrap_or_default();
    (status, state, log)
}

/// What holds after any graceful stop: the three tasks are each either in the outbox or still queued and
/// unstarted, none was cut mid-swab, and the stop was logged with the cell.
fn assert_nothing_cut_or_lost(state: &Path, log: &str) -> Vec<ResultReport> {
    let (queued, results) = (queue(state), outbox(state));
    assert!(queued.iter().all(|e| e.started_at_ms.is_none()), "a queued task was left started: {queued:?}");
    assert!(!results.is_empty(), "the swab in flight at SIGTERM has its result in the outbox");
    let mut ids: Vec<String> = queued.iter().map(|e| e.task.task_id.clone()).collect();
    ids.extend(results.iter().map(|r| r.task_id.clone()));
    ids.sort();
    assert_eq!(ids, ["r1-0000", "r1-0001", "r1-0002"], "every task once, in the outbox or the queue");
    for r in &results {
        assert_eq!(r.bundle_version, Some(4), "{}: the result names the bundle it ran", r.task_id);
        if let Outcome::Incomplete { reason } = &r.outcome {
            assert!(!reason.contains("in flight"), "{}: cut mid-swab: {reason}", r.task_id);
        }
    }
    assert!(log.contains("stop asked") && log.contains(CELL), "stop not logged with the cell:\n{log}");
    assert!(log.contains("stopped after"), "end of the stop not logged:\n{log}");
    results
}

#[tokio::test(flavor = "multi_thread")]
// The guard only serialises this process's wall-clock tests: the agent it runs loads both cores.
#[allow(clippy::await_holding_lock)]
async fn sigterm_during_a_swab_finishes_it_keeps_the_queue_and_exits_0() {
    let _g = swab_test_support::wall_clock_guard();
    let dir = tempfile::tempdir().unwrap();
    let (status, state, log) = sigterm_mid_swab(dir.path(), 20_000).await;
    assert_eq!(status.code(), Some(0), "clean exit after SIGTERM; log:\n{log}");
    let results = assert_nothing_cut_or_lost(&state, &log);
    assert!(
        results.iter().all(|r| r.outcome == Outcome::Complete),
        "the swab in flight finished within the stop timeout: {results:?}"
    );
    assert!(!queue(&state).is_empty(), "the stop takes no further task from the queue");
}

#[tokio::test(flavor = "multi_thread")]
// The guard only serialises this process's wall-clock tests: the agent it runs loads both cores.
#[allow(clippy::await_holding_lock)]
async fn sigterm_past_the_stop_timeout_retracts_the_swab_and_exits_0() {
    let _g = swab_test_support::wall_clock_guard();
    let dir = tempfile::tempdir().unwrap();
    let (status, state, log) = sigterm_mid_swab(dir.path(), 1).await;
    assert_eq!(status.code(), Some(0), "clean exit after SIGTERM; log:\n{log}");
    let results = assert_nothing_cut_or_lost(&state, &log);
    let retracted: Vec<_> = results
        .iter()
        .filter(|r| matches!(&r.outcome, Outcome::Incomplete { reason } if reason.starts_with("retracted")))
        .collect();
    assert_eq!(retracted.len(), 1, "the swab in flight retracted, reported incomplete: {results:?}");
    assert!(log.contains("retracting"), "the retract logged:\n{log}");
    assert!(!log.contains("fault latched"), "a retract for a stop latches no fault:\n{log}");
}
