//! Recordings and reports over Zenoh on loopback: agents whose executor records every swab (a synthetic
//! telemetry stream through the real tap and MCAP writer) run a round; `swabctl recordings get` (the
//! library's `RecordingFetcher::fetch_task`) fetches one in many bounded chunks, byte for byte, and the
//! reader opens it; unknown tasks, missing and damaged recordings and an offline agent are told apart;
//! `swabctl report` (`report::fetch_round_report`) writes the round's HTML from the coordinator's report
//! endpoint and the agents' recordings, reusing what it already fetched.

use std::path::{Path, PathBuf};
use std::time::Duration;

use swab_agent::cell::swab::{ControlMode, Phase, TraceRow};
use swab_agent::fleet::{self, Shutdown, SwabExecutor, TaskOutcome};
use swab_agent::hal::{secs_to_nanos, Pose, PAD_CELLS};
use swab_agent::record::{recording_path, tap, RecorderConfig, Recording, RecordingMeta, RecordingWriter};
use swab_common::bundle::VerifiedBundle;
use swab_common::proto::{Outcome, ResultMetrics, TaskAssignment};
use swab_coordinator::client::{ApiClient, FetchError, RecordingFetcher};
use swab_coordinator::report::{fetch_round_report, FetchProgress};
use swab_coordinator::{net, report, Store};
use swab_tests::{
    agent_config, bundle, enroll, free_port, signing_key, site, within, Client, Coordinator, TestModel, STEP,
};
use tokio::sync::watch;

/// Small chunks so that a few-hundred-kB recording takes many replies (the agents cap chunks at 1 MiB).
const CHUNK: u32 = 64 * 1024;

/// A simulated agent whose swabs are recorded: 2 s of telemetry at 500 Hz with a noisy 16x16 pad frame
/// every 5 cycles (noise, so zstd cannot shrink the file below a few chunks).
struct RecordingExecutor {
    dir: PathBuf,
}

fn row(k: u64) -> TraceRow {
    let t = k as f64 * 0.002;
    let track = k >= 100;
    TraceRow {
        t_s: t,
        phase: if track { Phase::Track } else { Phase::Transit },
        mode: if track { ControlMode::Hybrid } else { ControlMode::Position },
        force_n: if track { 8.0 + 0.2 * (t * 9.0).sin() } else { 0.0 },
        force_ref_n: if track { 8.0 } else { 0.0 },
        roll_rad: 0.01 * t,
        tcp: [0.4, 0.0, 0.2],
        plan_xy: [0.05, 0.05],
        region: 0,
        beta: 1.0,
        centroid: (track && k % 5 == 0).then_some([0.05, 0.05]),
        centroid_error_m: (track && k % 5 == 0).then_some(0.001),
        fuzzy_en: None,
        misaligned: false,
        unstable: false,
        tilt_rad: 0.0,
        lead_m: 0.0,
    }
}

fn record(dir: &Path, task: &TaskAssignment) -> Result<(), String> {
    let meta = RecordingMeta {
        task_id: task.task_id.clone(),
        attempt: task.attempt,
        plant: task.plant.clone(),
        cell: task.cell.clone(),
        site: task.site.id.clone(),
        bundle_version: Some(1),
        start_unix_ns: 1_700_000_000_000_000_000,
        site_origin_m: [0.35, -0.05, 0.05],
        pad_cell_m: swab_agent::hal::PAD_PITCH_M,
    };
    let path = recording_path(dir, &task.task_id).map_err(|e| e.to_string())?;
    let mut w =
        RecordingWriter::create(&path, &meta, &RecorderConfig::default()).map_err(|e| e.to_string())?;
    let (mut tx, mut rx) = tap(64);
    let pose = Pose::new(nalgebra::Vector3::new(0.4, 0.0, 0.2), nalgebra::UnitQuaternion::identity());
    let mut pad = [[0.0f64; PAD_CELLS]; PAD_CELLS];
    let mut lcg = swab_common::proto::stable_hash(&task.task_id);
    for k in 0..1000u64 {
        if k % 5 == 0 {
            for v in pad.iter_mut().flatten() {
                lcg = lcg.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                *v = (lcg >> 40) as f64 / (1u64 << 24) as f64;
            }
        }
        tx.cycle(secs_to_nanos(k as f64 * 0.002), &row(k), &pose, Some((k / 5) as u32), &pad);
        while let Some(e) = rx.pop() {
            w.write(&e).map_err(|e| e.to_string())?;
        }
    }
    w.finish(rx.dropped(), None).map_err(|e| e.to_string())?;
    Ok(())
}

impl SwabExecutor<TestModel> for RecordingExecutor {
    fn execute(
        &mut self,
        task: &TaskAssignment,
        _bundle: Option<&VerifiedBundle<TestModel>>,
        _live: &fleet::Live,
    ) -> TaskOutcome {
        let recorded = record(&self.dir, task);
        TaskOutcome {
            outcome: match recorded {
                Ok(()) => Outcome::Complete,
                Err(e) => Outcome::Incomplete { reason: format!("recording failed: {e}") },
            },
            metrics: Some(ResultMetrics {
                coverage_pct: 95.0,
                force_rmse_n: 0.2,
                centroid_error_mm: 1.0,
                fuzzy_en: 0.3,
                duration_s: 2.0,
            }),
            learning: None,
            fault: None,
            canary_guard: None,
        }
    }
}

struct RecordingAgent {
    recordings: PathBuf,
    session: zenoh::Session,
    stop: watch::Sender<Shutdown>,
    handle: tokio::task::JoinHandle<Result<(), fleet::FleetError>>,
}

impl RecordingAgent {
    async fn start(port: u16, cell: &str, sites: &[&str], state_dir: PathBuf) -> RecordingAgent {
        let session = within(STEP, "agent session", net::open_peer(&[], &[format!("tcp/127.0.0.1:{port}")]))
            .await
            .expect("agent session");
        let cfg = agent_config("p1", cell, sites.iter().map(|s| s.to_string()).collect(), state_dir);
        let recordings = cfg.recordings_dir.clone();
        std::fs::create_dir_all(&recordings).expect("recordings dir");
        let exec = RecordingExecutor { dir: recordings.clone() };
        let (stop, rx) = watch::channel(Shutdown::Run);
        let handle = tokio::spawn(fleet::run::<TestModel, _>(session.clone(), cfg, exec, rx));
        RecordingAgent { recordings, session, stop, handle }
    }

    async fn stop(self) {
        let _ = self.stop.send(Shutdown::Graceful);
        within(STEP, "agent stop", self.handle).await.expect("join").expect("agent ran cleanly");
        within(STEP, "agent close", self.session.close()).await.expect("close");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn recordings_are_fetched_in_chunks_and_reports_are_written_from_the_fleet() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("coord.db");
    let coord = Coordinator::start(port, &db).await;
    let (report_stop, report_rx) = watch::channel(false);
    let reports = tokio::spawn(report::serve(
        coord.session.clone(),
        Store::open(&db).expect("report store"),
        report_rx,
    ));
    enroll(&db, "p1", "c1");
    enroll(&db, "p1", "c2");
    let a1 = RecordingAgent::start(port, "c1", &["s1", "s2"], dir.path().join("a1")).await;
    let a2 = RecordingAgent::start(port, "c2", &["s3"], dir.path().join("a2")).await;
    let client = Client::connect(port).await;
    client.roll_out(&bundle(1, [[0.5, 0.0], [0.0, 0.5]], &signing_key())).await.expect("roll out");
    client
        .wait_status("both cells run bundle v1", STEP, |s| {
            s.cells.len() == 2
                && s.cells.iter().all(|c| {
                    c.live
                        && c.last_status
                            .as_ref()
                            .and_then(|st| st.bundle.as_ref())
                            .is_some_and(|b| b.version == 1)
                })
        })
        .await;
    client
        .dispatch("rr", vec![("p1".into(), vec![site("s1"), site("s2"), site("s3")])])
        .await
        .expect("dispatch");
    let results = client.wait_results("rr", 3, Duration::from_secs(30)).await;
    assert!(results.results.iter().all(|r| r.report.outcome == Outcome::Complete), "{:?}", results.results);

    // Loopback peers route only their own traffic (zenoh's peer_to_peer mode): the agents are linked to the
    // coordinator's session, so the fetch runs on it; in a deployment swabctl reaches the cells through
    // the routers (deploy/zenohd, whose ACL allows these queries).
    let api = ApiClient::new(coord.session.clone(), Duration::from_secs(3));
    let fetcher =
        RecordingFetcher::new(coord.session.clone(), Duration::from_secs(1)).with_chunk_len(CHUNK).unwrap();
    let cell_of = |task: &str| {
        let r = results.results.iter().find(|r| r.report.task_id == task).expect("result");
        r.report.cell.clone()
    };
    // s1 and s2 only c1 reaches, s3 only c2: rr-0000 and rr-0001 ran on c1, rr-0002 on c2.
    assert_eq!([cell_of("rr-0000"), cell_of("rr-0001"), cell_of("rr-0002")], ["c1", "c1", "c2"]);
    let agent_dir =
        |task: &str| if cell_of(task) == "c1" { a1.recordings.clone() } else { a2.recordings.clone() };

    // One recording, fetched in chunks from the cell that ran it, byte for byte, and it reads back.
    let out = dir.path().join("got/rr-0000.mcap");
    let mut seen = Vec::new();
    let mut on_bytes = |done: u64, total: u64| seen.push((done, total));
    let got = within(STEP, "fetch rr-0000", fetcher.fetch_task(&api, "rr-0000", &out, &mut on_bytes))
        .await
        .expect("fetched");
    let original = std::fs::read(agent_dir("rr-0000").join("rr-0000.mcap")).unwrap();
    let fetched = std::fs::read(&out).unwrap();
    assert!(fetched == original, "fetched {} bytes, the agent has {}", fetched.len(), original.len());
    assert_eq!((got.cell.as_str(), got.size), (cell_of("rr-0000").as_str(), original.len() as u64));
    assert_eq!(got.sha256, swab_common::bundle::sha256_hex(&original));
    let expected_chunks = original.len().div_ceil(CHUNK as usize) as u64;
    assert!(expected_chunks >= 3, "the recording ({} bytes) should span several chunks", original.len());
    assert_eq!(got.chunks, expected_chunks);
    assert!(!got.truncated);
    assert_eq!(seen.first(), Some(&(0, original.len() as u64)));
    assert_eq!(seen.last(), Some(&(original.len() as u64, original.len() as u64)));
    assert_eq!(seen.len() as u64, expected_chunks + 1, "one progress call per chunk, plus the start");
    let rec = Recording::open(&out).expect("the reader opens the fetched recording");
    assert_eq!(rec.meta.as_ref().map(|m| m.task_id.as_str()), Some("rr-0000"));
    let series = rec.series().expect("series");
    assert_eq!(series.force.len(), 1000, "every cycle's force sample");
    assert_eq!(series.pad_frames.len(), 200, "a pad frame every 5 cycles");
    assert!(!out.with_extension("mcap.part").exists(), "the partial file is renamed");

    // The report: round data from the coordinator, the three recordings from their agents.
    let report_dir = dir.path().join("report");
    let mut events = Vec::new();
    let mut on_progress = |p: FetchProgress<'_>| {
        if !matches!(p, FetchProgress::Bytes { .. }) {
            events.push(format!("{p:?}"));
        }
    };
    let r = within(STEP, "report", fetch_round_report(&api, &fetcher, "rr", &report_dir, &mut on_progress))
        .await
        .expect("report");
    assert_eq!(r.files.html, report_dir.join("round-rr.html"));
    assert_eq!((r.files.tasks, r.fetched.len(), r.reused.len()), (3, 3, 0));
    assert!(
        r.failed.is_empty() && r.files.missing_recordings.is_empty() && r.files.damaged_recordings.is_empty()
    );
    assert_eq!(events.first().map(String::as_str), Some("Start { tasks: 3 }"));
    assert_eq!(events.iter().filter(|e| e.starts_with("TaskDone")).count(), 3);
    let html = std::fs::read_to_string(&r.files.html).unwrap();
    assert!(html.contains("3 tasks: 3 complete, 0 incomplete, 0 without a result."), "summary");
    assert_eq!(
        html.matches("<svg").count(),
        12,
        "heat map and its colour scale, force and centroid plots for each of 3 sites"
    );
    for s in ["s1", "s2", "s3"] {
        assert!(html.contains(&format!("id=\"site-p1-{s}\"")), "section of {s}");
    }
    // Again: every recording is already there with the agent's digest.
    let r = within(STEP, "report again", fetch_round_report(&api, &fetcher, "rr", &report_dir, &mut |_| {}))
        .await
        .expect("report");
    assert_eq!((r.fetched.len(), r.reused.len()), (0, 3));

    // Clear errors: an unknown task, a missing recording, a damaged one, an offline agent.
    let e = within(
        STEP,
        "unknown",
        fetcher.fetch_task(&api, "rr-0099", &dir.path().join("x.mcap"), &mut |_, _| {}),
    )
    .await
    .unwrap_err();
    assert!(matches!(&e, FetchError::UnknownTask { task_id, .. } if task_id == "rr-0099"), "{e}");
    std::fs::remove_file(agent_dir("rr-0001").join("rr-0001.mcap")).unwrap();
    let e = within(
        STEP,
        "missing",
        fetcher.fetch_task(&api, "rr-0001", &dir.path().join("y.mcap"), &mut |_, _| {}),
    )
    .await
    .unwrap_err();
    assert!(matches!(&e, FetchError::Missing { task_id, .. } if task_id == "rr-0001"), "{e}");
    std::fs::write(agent_dir("rr-0002").join("rr-0002.mcap"), vec![7u8; 200_000]).unwrap();
    let damaged_out = dir.path().join("z.mcap");
    let e = within(STEP, "damaged", fetcher.fetch_task(&api, "rr-0002", &damaged_out, &mut |_, _| {}))
        .await
        .unwrap_err();
    assert!(matches!(&e, FetchError::Damaged { task_id, .. } if task_id == "rr-0002"), "{e}");
    assert_eq!(std::fs::read(&damaged_out).unwrap().len(), 200_000, "an intact copy of a bad file is kept");

    a1.stop().await;
    let e = within(
        STEP,
        "offline",
        fetcher.fetch_task(&api, "rr-0000", &dir.path().join("o.mcap"), &mut |_, _| {}),
    )
    .await
    .unwrap_err();
    assert!(
        matches!(&e, FetchError::AgentOffline { plant, cell, .. } if plant == "p1" && cell == "c1"),
        "{e}"
    );
    // The report still comes out, naming what it could not fetch and why.
    let fresh = dir.path().join("report2");
    let r = within(STEP, "report offline", fetch_round_report(&api, &fetcher, "rr", &fresh, &mut |_| {}))
        .await
        .expect("report");
    let why: Vec<(&str, &str)> = r
        .failed
        .iter()
        .map(|(t, e)| {
            let kind = match e {
                FetchError::AgentOffline { .. } => "offline",
                FetchError::Damaged { .. } => "damaged",
                _ => "other",
            };
            (t.as_str(), kind)
        })
        .collect();
    assert_eq!(why, vec![("rr-0000", "offline"), ("rr-0001", "offline"), ("rr-0002", "damaged")]);
    assert_eq!(r.files.tasks, 3);
    assert_eq!(r.files.missing_recordings, vec!["rr-0000".to_string(), "rr-0001".to_string()]);
    assert_eq!(r.files.damaged_recordings, vec!["rr-0002".to_string()]);

    a2.stop().await;
    let _ = report_stop.send(true);
    within(STEP, "report server stop", reports).await.expect("join").expect("report server");
    within(STEP, "client close", client.session.close()).await.expect("close");
    coord.stop().await;
}
