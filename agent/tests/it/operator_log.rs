//! The operator's log of `swab-agent run` on the simulated cell, its stderr made the journal's stream
//! (`JOURNAL_STREAM` naming the log file, as systemd does): a swab's whole story (received, started, each
//! phase, how it ended, with the plant, cell and task as fields) and a fault's (what, where, the last
//! trusted pose, what was done, what to do next) can be read from it, each line with the journal's
//! priority prefix; `swab-agent status` says running, faulted or stopped with its exit code.

use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use swab_common::proto::{Outcome, ResultReport};

use crate::graceful_stop::{
    agent_files_with, listening_session, offer_until_accepted, outbox, task, wait_exit, CELL, PLANT, STEP,
};

/// A running agent with its stderr in `dir/agent.log`, marked as the journal's stream.
fn spawn_agent(config: &Path, log: &Path) -> Child {
    let file = std::fs::File::create(log).unwrap();
    let meta = file.metadata().unwrap();
    Command::new(env!("CARGO_BIN_EXE_swab-agent"))
        .args(["run", "--config"])
        .arg(config)
        .env_remove("RUST_LOG")
        .env_remove("NOTIFY_SOCKET")
        .env("JOURNAL_STREAM", format!("{}:{}", meta.dev(), meta.ino()))
        .stdout(Stdio::null())
        .stderr(file)
        .spawn()
        .expect("swab-agent starts")
}

/// `swab-agent status --config FILE`: its exit code and line.
fn status(config: &Path) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_swab-agent"))
        .args(["status", "--config"])
        .arg(config)
        .env_remove("RUST_LOG")
        .output()
        .expect("swab-agent status runs");
    (out.status.code(), String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Offers one task and waits until its result is in the outbox; returns it.
async fn swab_one(session: &zenoh::Session, state: &Path) -> ResultReport {
    offer_until_accepted(session, &task(0), Instant::now() + STEP).await;
    let deadline = Instant::now() + STEP;
    loop {
        if let Some(r) = std::fs::read_dir(state.join("outbox")).ok().and_then(|_| outbox(state).pop()) {
            return r;
        }
        assert!(Instant::now() < deadline, "no result within {STEP:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Stops the agent with SIGTERM and returns its log.
async fn stop(mut child: Child, log: &Path) -> String {
    // SAFETY: kill(2) on the child we spawned, by its pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0, "SIGTERM sent");
    let status = tokio::task::spawn_blocking(move || wait_exit(&mut child)).await.unwrap();
    let text = std::fs::read_to_string(log).unwrap_or_default();
    assert_eq!(status.code(), Some(0), "clean exit after SIGTERM; log:\n{text}");
    text
}

/// The lines of `log` about task `r1-0000` that contain `what`.
fn lines_with<'a>(log: &'a str, what: &str) -> Vec<&'a str> {
    log.lines().filter(|l| l.contains(what)).collect()
}

fn assert_cell_fields(line: &str) {
    for field in [format!("plant={PLANT}"), format!("cell={CELL}"), "task=r1-0000".to_string()] {
        assert!(line.contains(&field), "{field} missing from {line:?}");
    }
}

#[tokio::test(flavor = "multi_thread")]
// The guard only serialises this process's wall-clock tests: the agent it runs loads both cores.
#[allow(clippy::await_holding_lock)]
async fn a_swab_leaves_its_story_in_the_journal_and_status_says_running_then_stopped() {
    let _g = swab_test_support::wall_clock_guard();
    let dir = tempfile::tempdir().unwrap();
    let port = swab_test_support::free_port();
    let session = listening_session(port).await;
    let config = agent_files_with(dir.path(), port, 20_000, None);
    let log = dir.path().join("agent.log");
    let child = spawn_agent(&config, &log);
    let result = swab_one(&session, &dir.path().join("state")).await;
    assert_eq!(result.outcome, Outcome::Complete, "{result:?}");
    let (code, line) = status(&config);
    assert_eq!(code, Some(0), "running: {line}");
    assert!(
        line.starts_with(&format!("{PLANT}/{CELL}: RUNNING, idle")) && line.contains("bundle v4"),
        "{line}"
    );
    let text = stop(child, &log).await;
    let _ = tokio::time::timeout(STEP, session.close()).await;

    assert!(!text.contains('\u{1b}'), "no colour codes in the journal:\n{text}");
    for l in text.lines().filter(|l| !l.trim().is_empty()) {
        assert!(
            ["<3>", "<4>", "<6>", "<7>"].iter().any(|p| l.starts_with(p)),
            "every journal line starts with its priority: {l:?}"
        );
    }
    let story = [
        ("task received", "<6>"),
        ("task started", "<6>"),
        ("phase Transit at 0.00 s", "<6>"),
        ("phase Approach", "<6>"),
        ("phase Align", "<6>"),
        ("phase Track", "<6>"),
        ("phase Retract", "<6>"),
        ("task ended complete", "<6>"),
    ];
    let mut last = 0;
    for (what, priority) in story {
        let found = lines_with(&text, what);
        assert_eq!(found.len(), 1, "{what:?} once in the log:\n{text}");
        assert!(found[0].starts_with(priority), "{what} at {priority}: {}", found[0]);
        assert_cell_fields(found[0]);
        let at = text.find(found[0]).unwrap();
        assert!(at >= last, "{what} out of order:\n{text}");
        last = at;
    }
    let ended = lines_with(&text, "task ended complete")[0];
    assert!(ended.contains("outcome=\"complete\"") && ended.contains("coverage_pct="), "{ended}");
    let m = result.metrics.expect("a complete swab has metrics");
    assert!(ended.contains(&format!("coverage {:.1} %", m.coverage_pct)), "{ended}");
    assert!(
        lines_with(&text, "coordinator not answering").len() == 1,
        "the silent coordinator once:\n{text}"
    );
    assert!(lines_with(&text, "Zenoh session up").len() == 1, "the session's link once:\n{text}");

    let (code, line) = status(&config);
    assert_eq!(code, Some(4), "stopped: {line}");
    assert!(line.contains("STOPPED at") && line.contains("systemctl start swab-agent"), "{line}");
}

#[tokio::test(flavor = "multi_thread")]
// The guard only serialises this process's wall-clock tests: the agent it runs loads both cores.
#[allow(clippy::await_holding_lock)]
async fn a_fault_leaves_what_happened_and_what_to_do_and_status_says_faulted() {
    let _g = swab_test_support::wall_clock_guard();
    let dir = tempfile::tempdir().unwrap();
    // The robot's safety system latches a protective stop 30 s into the cell's (virtual) time: mid-swab.
    let sim = dir.path().join("sim.json");
    std::fs::write(&sim, r#"{"faults": [{"at_s": 30.0, "kind": "ProtectiveStop"}]}"#).unwrap();
    let port = swab_test_support::free_port();
    let session = listening_session(port).await;
    let config = agent_files_with(dir.path(), port, 20_000, Some(&sim));
    let log = dir.path().join("agent.log");
    let child = spawn_agent(&config, &log);
    let result = swab_one(&session, &dir.path().join("state")).await;
    assert!(
        matches!(&result.outcome, Outcome::Incomplete { reason } if reason.contains("ProtectiveStop")),
        "{result:?}"
    );
    // The worker latches the fault once the result is written: wait for the status to say so.
    let deadline = Instant::now() + STEP;
    let (code, line) = loop {
        let (code, line) = status(&config);
        if code == Some(3) || Instant::now() > deadline {
            break (code, line);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(code, Some(3), "faulted: {line}");
    assert!(line.contains("FAULTED since") && line.contains("in task r1-0000#0"), "{line}");
    assert!(line.contains("ProtectiveStop") && line.contains("swabctl cell clear"), "{line}");
    let text = stop(child, &log).await;
    let _ = tokio::time::timeout(STEP, session.close()).await;

    let faults = lines_with(&text, "fault in ");
    assert_eq!(faults.len(), 1, "one fault event:\n{text}");
    let f = faults[0];
    assert!(f.starts_with("<3>"), "a fault is an error: {f}");
    assert_cell_fields(f);
    assert!(f.contains("robot safety system is in ProtectiveStop"), "what: {f}");
    assert!(f.contains("last trusted TCP [") && f.contains("] m"), "the last trusted pose: {f}");
    assert!(
        f.contains("retracted from the last trusted pose") || f.contains("protective stop"),
        "what was done: {f}"
    );
    assert!(f.contains("next: inspect the cell"), "what to do next: {f}");
    let phase = lines_with(&text, "phase Faulted");
    assert_eq!(phase.len(), 1, "the swab's phases end in Faulted:\n{text}");
    let ended = lines_with(&text, "task ended incomplete");
    assert!(ended.len() == 1 && ended[0].starts_with("<4>"), "{ended:?}");
    assert!(text.find(phase[0]) < text.find(f) && text.find(f) < text.find(ended[0]), "in order:\n{text}");
}
