//! The cell's last status on disk (`<state_dir>/status.json`), written by the fleet link at every status
//! publication and once more when it stops, and read by `swab-agent status`: one line a person at 3 a.m.
//! can act on (state, fault, since when, what to do next), with an exit code a script can test.
//!
//! Written by rename from a temporary file, so a reader never sees half a file; not fsynced (it is
//! rewritten every `[timings] status_period_ms`, and a lost one only makes the status look older).

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use swab_common::proto::{AgentStatus, CellState};

use super::{now_ms, AgentConfig};

/// The file's name in the state directory.
pub const FILE_NAME: &str = "status.json";

/// What the file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusFile {
    pub status: AgentStatus,
    /// How often the running agent rewrites the file: older than a few periods means it is not running.
    pub status_period_ms: u64,
    /// Set by the last write of a graceful stop.
    #[serde(default)]
    pub stopped_at_ms: Option<u64>,
}

/// The status file of `state_dir`.
pub fn path(state_dir: &Path) -> PathBuf {
    state_dir.join(FILE_NAME)
}

/// Writes `status` (the running agent's).
pub fn write(cfg: &AgentConfig, status: &AgentStatus) -> std::io::Result<()> {
    write_file(cfg, status, None)
}

/// Writes `status` as the last one of a stopped agent.
pub fn write_stopped(cfg: &AgentConfig, status: &AgentStatus) -> std::io::Result<()> {
    write_file(cfg, status, Some(now_ms()))
}

fn write_file(cfg: &AgentConfig, status: &AgentStatus, stopped_at_ms: Option<u64>) -> std::io::Result<()> {
    let file = StatusFile {
        status: status.clone(),
        status_period_ms: cfg.status_period.as_millis() as u64,
        stopped_at_ms,
    };
    let bytes = serde_json::to_vec_pretty(&file).map_err(std::io::Error::other)?;
    let target = path(&cfg.state_dir);
    let tmp = target.with_extension("json.tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, &target)
}

/// What `swab-agent status` concluded; the exit code tells a script.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Running, idle or swabbing (exit 0).
    Running,
    /// Running with a latched fault: a person must act (exit 3).
    Faulted,
    /// Not running, or its status is unknown (exit 4).
    NotRunning,
}

impl Verdict {
    pub fn exit_code(self) -> u8 {
        match self {
            Verdict::Running => 0,
            Verdict::Faulted => 3,
            Verdict::NotRunning => 4,
        }
    }
}

/// A status file older than this many status periods (and 5 s) means the agent is not running.
pub const STALE_PERIODS: u64 = 3;

fn utc(ms: u64) -> String {
    let t = UNIX_EPOCH + Duration::from_millis(ms);
    humantime::format_rfc3339_seconds(t).to_string().replace('T', " ").replace('Z', " UTC")
}

fn ago(now_ms: u64, ms: u64) -> String {
    let secs = now_ms.saturating_sub(ms) / 1000;
    humantime::format_duration(Duration::from_secs(secs)).to_string()
}

/// The one line for the status file `file` (None: there is none at `path`), read at `now_ms`.
pub fn summarise(file: Option<&StatusFile>, path: &Path, now_ms: u64) -> (Verdict, String) {
    let Some(f) = file else {
        return (
            Verdict::NotRunning,
            format!(
                "NO STATUS: {} does not exist (the agent has not run with this state_dir). Next: start it \
                 (systemctl start swab-agent) and read its log (journalctl -u swab-agent)",
                path.display()
            ),
        );
    };
    let s = &f.status;
    let who = format!("{}/{}", s.plant, s.cell);
    let work = format!(
        "{} queued, {} results unacknowledged, bundle {}",
        s.queue_len,
        s.outbox_len,
        s.bundle.as_ref().map_or("none".to_string(), |b| format!("v{}", b.version))
    );
    let stale_ms = (STALE_PERIODS * f.status_period_ms).max(5000);
    let state = match &s.state {
        CellState::Idle => "idle".to_string(),
        CellState::Busy { task } => format!("swabbing {}#{}", task.task_id, task.attempt),
        CellState::Faulted { fault, .. } => format!("faulted ({fault})"),
    };
    if let Some(at) = f.stopped_at_ms {
        return (
            Verdict::NotRunning,
            format!(
                "{who}: STOPPED at {} ({} ago), last state {state}; {work}. Next: start it (systemctl start \
                 swab-agent); the queue and results on disk resume",
                utc(at),
                ago(now_ms, at)
            ),
        );
    }
    if now_ms.saturating_sub(s.at_ms) > stale_ms {
        return (
            Verdict::NotRunning,
            format!(
                "{who}: NOT RUNNING: status last written {} ({} ago), last state {state}. Next: systemctl status \
                 swab-agent and journalctl -u swab-agent (it may have crashed or hung)",
                utc(s.at_ms),
                ago(now_ms, s.at_ms)
            ),
        );
    }
    match &s.state {
        CellState::Faulted { fault, since_ms, task, next_step } => {
            let since = since_ms
                .map_or("an unknown time".to_string(), |t| format!("{} ({} ago)", utc(t), ago(now_ms, t)));
            let task =
                task.as_ref().map_or(String::new(), |t| format!(" in task {}#{}", t.task_id, t.attempt));
            let next = next_step.as_deref().unwrap_or(swab_common::proto::FAULT_NEXT_STEP);
            (Verdict::Faulted, format!("{who}: FAULTED since {since}{task}: {fault}; {work}. Next: {next}"))
        }
        _ => {
            let next = match (&s.bundle, &s.bundle_refusal) {
                (None, Some(r)) => format!(
                    "no model bundle, the robot does not move: the last one was refused ({}); publish one signed \
                     with the key this cell pins",
                    r.reason
                ),
                (None, None) => "no model bundle, the robot does not move: publish one for tool type ".to_string()
                    + &s.tool_type,
                (Some(_), Some(r)) => format!("a newer bundle was refused ({}); the cell runs its current one", r.reason),
                (Some(_), None) => "nothing to do".to_string(),
            };
            (Verdict::Running, format!("{who}: RUNNING, {state}; {work}. Next: {next}"))
        }
    }
}

/// Reads the status file of `state_dir`: `None` when there is none, an error naming the file when it is
/// unreadable or not a status.
pub fn read(state_dir: &Path) -> Result<Option<StatusFile>, String> {
    let p = path(state_dir);
    match std::fs::read(&p) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| format!("{} is not a status file: {e}", p.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(format!("cannot read {}: {e}", p.display())),
    }
}

/// Unix ms now (for `swab-agent status`).
pub fn now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use swab_common::proto::{BundleRef, TaskRef, PROTO_VERSION};

    fn status(state: CellState, at_ms: u64) -> StatusFile {
        StatusFile {
            status: AgentStatus {
                proto: PROTO_VERSION,
                plant: "p1".into(),
                cell: "c1".into(),
                tool_type: "sponge-std".into(),
                sites: vec![],
                state,
                queue_len: 2,
                queue_capacity: 64,
                outbox_len: 1,
                bundle: Some(BundleRef {
                    tool_type: "sponge-std".into(),
                    version: 4,
                    payload_sha256: "ab".into(),
                }),
                bundle_refusal: None,
                seq: 9,
                at_ms,
            },
            status_period_ms: 1000,
            stopped_at_ms: None,
        }
    }

    #[test]
    fn each_state_gives_its_line_and_exit_code() {
        let now = 1_800_000_000_000;
        let p = Path::new("/var/lib/swabfleet/agent/status.json");
        let (v, line) = summarise(Some(&status(CellState::Idle, now - 800)), p, now);
        assert_eq!(v, Verdict::Running);
        assert!(
            line.starts_with("p1/c1: RUNNING, idle; 2 queued, 1 results unacknowledged, bundle v4"),
            "{line}"
        );
        let faulted = CellState::Faulted {
            fault: "robot safety system is in ProtectiveStop (in Track)".into(),
            since_ms: Some(now - 600_000),
            task: Some(TaskRef { task_id: "r1-0003".into(), attempt: 0 }),
            next_step: Some("clear it".into()),
        };
        let (v, line) = summarise(Some(&status(faulted.clone(), now - 500)), p, now);
        assert_eq!((v, v.exit_code()), (Verdict::Faulted, 3));
        assert!(
            line.contains("FAULTED since 2027-01-15 07:50:00 UTC")
                && line.contains("(10m ago) in task r1-0003#0"),
            "{line}"
        );
        assert!(line.contains("ProtectiveStop") && line.ends_with("Next: clear it"), "{line}");
        // The agent stopped writing: not running, whatever the file last said.
        let (v, line) = summarise(Some(&status(faulted, now - 60_000)), p, now);
        assert_eq!((v, v.exit_code()), (Verdict::NotRunning, 4));
        assert!(
            line.contains("NOT RUNNING") && line.contains("1m ago") && line.contains("faulted"),
            "{line}"
        );
        let mut stopped = status(CellState::Idle, now - 60_000);
        stopped.stopped_at_ms = Some(now - 60_000);
        assert!(summarise(Some(&stopped), p, now).1.contains("STOPPED at"));
        let (v, line) = summarise(None, p, now);
        assert_eq!(v, Verdict::NotRunning);
        assert!(line.contains("status.json does not exist"), "{line}");
        let mut no_bundle = status(CellState::Idle, now);
        no_bundle.status.bundle = None;
        assert!(summarise(Some(&no_bundle), p, now).1.contains("the robot does not move"));
    }

    #[test]
    fn the_file_round_trips_and_a_bad_one_is_named() {
        let d = tempfile::tempdir().unwrap();
        assert_eq!(read(d.path()), Ok(None));
        let f = status(CellState::Idle, 5);
        std::fs::write(path(d.path()), serde_json::to_vec(&f).unwrap()).unwrap();
        assert_eq!(read(d.path()), Ok(Some(f)));
        std::fs::write(path(d.path()), "{").unwrap();
        assert!(read(d.path()).unwrap_err().contains("status.json is not a status file"));
    }
}
