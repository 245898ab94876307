//! The agent's durable state: the accepted queue, the result outbox, the ledger of idempotency keys seen,
//! and the current bundle. Every change is an atomic file write (temp file, fsync, rename, fsync of the
//! directory), so a crash leaves either the old or the new version of each file.

use std::collections::{BTreeMap, HashSet};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use swab_common::proto::{Outcome, ResultReport, TaskAssignment, PROTO_VERSION};

use super::FleetError;

/// One accepted task on disk; `started_at_ms` is set (durably) before the swab starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueueEntry {
    pub seq: u64,
    pub task: TaskAssignment,
    pub started_at_ms: Option<u64>,
    /// The bundle version the swab started with (recorded with `started_at_ms`), so that a swab cut short
    /// by a crash is still reported with the bundle it ran.
    #[serde(default)]
    pub bundle_version: Option<u64>,
    /// When the cell accepted the offer (unix ms); an entry older than the agent's `offer_recheck` is
    /// confirmed with the coordinator before it starts. `None` (a queue from before): treated as old.
    #[serde(default)]
    pub accepted_at_ms: Option<u64>,
}

/// The queue, outbox and ledger, mirrored in memory.
#[derive(Debug)]
pub struct DurableState {
    dir: PathBuf,
    queue: BTreeMap<u64, QueueEntry>,
    next_seq: u64,
    outbox: BTreeMap<String, ResultReport>,
    seen: HashSet<String>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> FleetError + '_ {
    move |source| FleetError::Io { path: path.to_path_buf(), source }
}

/// Writes `bytes` to `path` atomically and durably.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), FleetError> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io_err(path))?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

fn sync_dir(dir: &Path) -> Result<(), FleetError> {
    fs::File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))
}

fn remove_durably(path: &Path) -> Result<(), FleetError> {
    match fs::remove_file(path) {
        Ok(()) => sync_dir(path.parent().unwrap_or(Path::new("."))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(FleetError::Io { path: path.to_path_buf(), source: e }),
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, FleetError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    serde_json::from_slice(&bytes).map_err(|source| FleetError::Corrupt { path: path.to_path_buf(), source })
}

fn json_files(dir: &Path) -> Result<Vec<PathBuf>, FleetError> {
    let mut out = Vec::new();
    for entry in fs::read_dir(dir).map_err(io_err(dir))? {
        let p = entry.map_err(io_err(dir))?.path();
        match p.extension().and_then(|e| e.to_str()) {
            Some("json") => out.push(p),
            // A temp file is a write that never reached its rename: the old state stands.
            Some("tmp") => remove_durably(&p)?,
            _ => {}
        }
    }
    out.sort();
    Ok(out)
}

impl DurableState {
    /// Opens (or creates) the state under `dir`. A swab that was in flight when the agent died is turned
    /// into an incomplete result in the outbox: it is reported, never silently redone.
    pub fn open(dir: &Path, now_ms: u64) -> Result<Self, FleetError> {
        for sub in ["queue", "outbox", "seen", "bundle"] {
            fs::create_dir_all(dir.join(sub)).map_err(io_err(dir))?;
        }
        let mut state = DurableState {
            dir: dir.to_path_buf(),
            queue: BTreeMap::new(),
            next_seq: 0,
            outbox: BTreeMap::new(),
            seen: HashSet::new(),
        };
        for p in json_files(&dir.join("outbox"))? {
            let r: ResultReport = read_json(&p)?;
            state.outbox.insert(r.idempotency_key.clone(), r);
        }
        for entry in fs::read_dir(dir.join("seen")).map_err(io_err(dir))? {
            let p = entry.map_err(io_err(dir))?.path();
            if let Some(key) = p.file_name().and_then(|n| n.to_str()).and_then(|n| hex::decode(n).ok()) {
                state.seen.insert(String::from_utf8_lossy(&key).into_owned());
            }
        }
        for p in json_files(&dir.join("queue"))? {
            let e: QueueEntry = read_json(&p)?;
            state.next_seq = state.next_seq.max(e.seq + 1);
            state.queue.insert(e.seq, e);
        }
        let interrupted: Vec<u64> =
            state.queue.values().filter(|e| e.started_at_ms.is_some()).map(|e| e.seq).collect();
        for seq in interrupted {
            let e = state.queue[&seq].clone();
            let report = result_for(
                &e.task,
                e.started_at_ms,
                now_ms,
                e.bundle_version,
                None,
                Outcome::Incomplete { reason: "agent stopped while the swab was in flight".into() },
            );
            state.finish(seq, report)?;
        }
        Ok(state)
    }

    fn queue_path(&self, seq: u64) -> PathBuf {
        self.dir.join("queue").join(format!("{seq:020}.json"))
    }

    fn outbox_path(&self, key: &str) -> PathBuf {
        self.dir.join("outbox").join(format!("{}.json", hex::encode(key)))
    }

    fn seen_path(&self, key: &str) -> PathBuf {
        self.dir.join("seen").join(hex::encode(key))
    }

    /// Whether this idempotency key is queued, in the outbox or already done.
    pub fn knows(&self, key: &str) -> bool {
        self.seen.contains(key)
            || self.outbox.contains_key(key)
            || self.queue.values().any(|e| e.task.idempotency_key == key)
    }

    pub fn queue_len(&self) -> usize {
        self.queue.len()
    }

    pub fn outbox(&self) -> impl Iterator<Item = &ResultReport> {
        self.outbox.values()
    }

    pub fn outbox_len(&self) -> usize {
        self.outbox.len()
    }

    pub fn queued_keys(&self) -> Vec<String> {
        self.queue.values().map(|e| e.task.idempotency_key.clone()).collect()
    }

    /// Durably appends a task accepted at `now_ms`.
    pub fn enqueue(&mut self, task: TaskAssignment, now_ms: u64) -> Result<(), FleetError> {
        let entry = QueueEntry {
            seq: self.next_seq,
            task,
            started_at_ms: None,
            bundle_version: None,
            accepted_at_ms: Some(now_ms),
        };
        atomic_write(&self.queue_path(entry.seq), &serde_json::to_vec(&entry).unwrap_or_default())?;
        self.next_seq += 1;
        self.queue.insert(entry.seq, entry);
        Ok(())
    }

    /// The oldest task not yet started.
    pub fn next_unstarted(&self) -> Option<&QueueEntry> {
        self.queue.values().find(|e| e.started_at_ms.is_none())
    }

    /// Durably marks a task started with bundle `bundle_version`, before the arm moves.
    pub fn mark_started(
        &mut self,
        seq: u64,
        now_ms: u64,
        bundle_version: Option<u64>,
    ) -> Result<(), FleetError> {
        let path = self.queue_path(seq);
        let Some(entry) = self.queue.get_mut(&seq) else {
            return Err(FleetError::MissingQueueEntry { path, seq });
        };
        entry.started_at_ms = Some(now_ms);
        entry.bundle_version = bundle_version;
        let bytes = serde_json::to_vec(entry).unwrap_or_default();
        atomic_write(&path, &bytes)
    }

    /// Durably moves a task's result to the outbox, records its key, and drops it from the queue, in that
    /// order: a crash in between leaves a duplicate the idempotency key absorbs, never a loss.
    pub fn finish(&mut self, seq: u64, report: ResultReport) -> Result<(), FleetError> {
        let key = report.idempotency_key.clone();
        atomic_write(&self.outbox_path(&key), &serde_json::to_vec(&report).unwrap_or_default())?;
        self.outbox.insert(key.clone(), report);
        self.mark_seen(&key)?;
        remove_durably(&self.queue_path(seq))?;
        self.queue.remove(&seq);
        Ok(())
    }

    fn mark_seen(&mut self, key: &str) -> Result<(), FleetError> {
        atomic_write(&self.seen_path(key), b"")?;
        self.seen.insert(key.to_string());
        Ok(())
    }

    /// Drops an unstarted task the coordinator superseded; returns whether it was dropped.
    pub fn cancel(&mut self, key: &str) -> Result<bool, FleetError> {
        let Some(seq) = self
            .queue
            .values()
            .find(|e| e.task.idempotency_key == key && e.started_at_ms.is_none())
            .map(|e| e.seq)
        else {
            return Ok(false);
        };
        self.mark_seen(key)?;
        remove_durably(&self.queue_path(seq))?;
        self.queue.remove(&seq);
        Ok(true)
    }

    /// The coordinator committed this result: drop it from the outbox.
    pub fn acknowledge(&mut self, key: &str) -> Result<bool, FleetError> {
        if self.outbox.remove(key).is_none() {
            return Ok(false);
        }
        remove_durably(&self.outbox_path(key))?;
        Ok(true)
    }

    /// Persists the envelope of the bundle switched in for `tool_type`.
    pub fn save_bundle(&self, tool_type: &str, envelope: &[u8]) -> Result<(), FleetError> {
        atomic_write(&self.dir.join("bundle").join(format!("{tool_type}.json")), envelope)
    }

    /// The envelope saved for `tool_type`, if any.
    pub fn load_bundle(&self, tool_type: &str) -> Result<Option<Vec<u8>>, FleetError> {
        let p = self.dir.join("bundle").join(format!("{tool_type}.json"));
        match fs::read(&p) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(FleetError::Io { path: p, source: e }),
        }
    }
}

/// Builds the result of one attempt.
pub fn result_for(
    task: &TaskAssignment,
    started_at_ms: Option<u64>,
    finished_at_ms: u64,
    bundle_version: Option<u64>,
    metrics: Option<swab_common::proto::ResultMetrics>,
    outcome: Outcome,
) -> ResultReport {
    ResultReport {
        proto: PROTO_VERSION,
        task_id: task.task_id.clone(),
        attempt: task.attempt,
        idempotency_key: task.idempotency_key.clone(),
        round_id: task.round_id.clone(),
        plant: task.plant.clone(),
        cell: task.cell.clone(),
        site_id: task.site.id.clone(),
        sample_id: format!("{}-{}-{}-{}", task.plant, task.cell, task.task_id, task.attempt),
        bundle_version,
        started_at_ms,
        finished_at_ms,
        metrics,
        outcome,
        canary_guard: None,
    }
}

#[cfg(test)]
pub(in crate::fleet) mod tests {
    use super::*;
    use swab_common::proto::{idempotency_key, Site};

    /// A queued task `t<n>` for cell `p/c` (shared with the handlers' tests).
    pub(in crate::fleet) fn task(n: u32) -> TaskAssignment {
        TaskAssignment {
            proto: PROTO_VERSION,
            task_id: format!("t{n}"),
            attempt: 0,
            idempotency_key: idempotency_key(&format!("t{n}"), 0),
            round_id: "r".into(),
            plant: "p".into(),
            cell: "c".into(),
            site: Site { id: "s".into(), zone: 2, location: "wall".into(), area_cm2: 100.0 },
            plan: swab_common::plan::ZigzagSpec::default(),
            target_force_n: 5.0,
            tool_type: "sponge".into(),
            min_bundle_version: None,
            offer_deadline_ms: None,
        }
    }

    #[test]
    fn queue_and_outbox_survive_reopen_and_in_flight_becomes_incomplete() {
        let dir = tempfile::tempdir().unwrap();
        {
            let mut s = DurableState::open(dir.path(), 0).unwrap();
            for n in 0..3 {
                s.enqueue(task(n), 0).unwrap();
            }
            let first = s.next_unstarted().unwrap().seq;
            s.mark_started(first, 10, Some(3)).unwrap();
            let done =
                result_for(&task(9), Some(1), 2, None, None, Outcome::Incomplete { reason: "x".into() });
            s.outbox.insert(done.idempotency_key.clone(), done.clone());
            atomic_write(&s.outbox_path(&done.idempotency_key), &serde_json::to_vec(&done).unwrap()).unwrap();
            // A torn write left behind by a crash.
            fs::write(dir.path().join("queue").join("x.tmp"), b"{").unwrap();
        }
        let s = DurableState::open(dir.path(), 50).unwrap();
        assert_eq!(s.queue_len(), 2, "two unstarted tasks remain queued");
        assert_eq!(s.next_unstarted().unwrap().task.task_id, "t1");
        let interrupted = s.outbox().find(|r| r.task_id == "t0").expect("in-flight swab reported");
        assert_eq!(interrupted.started_at_ms, Some(10));
        assert_eq!(interrupted.bundle_version, Some(3), "the bundle the interrupted swab ran");
        assert!(
            matches!(&interrupted.outcome, Outcome::Incomplete { reason } if reason.contains("in flight"))
        );
        assert_eq!(s.outbox_len(), 2);
        assert!(s.knows(&idempotency_key("t0", 0)) && s.knows(&idempotency_key("t2", 0)));
        assert!(!dir.path().join("queue").join("x.tmp").exists());
    }

    #[test]
    fn ack_and_cancel_are_durable() {
        let dir = tempfile::tempdir().unwrap();
        let key0 = idempotency_key("t0", 0);
        {
            let mut s = DurableState::open(dir.path(), 0).unwrap();
            s.enqueue(task(0), 0).unwrap();
            s.enqueue(task(1), 0).unwrap();
            let seq = s.next_unstarted().unwrap().seq;
            s.mark_started(seq, 1, Some(1)).unwrap();
            s.finish(
                seq,
                result_for(&task(0), Some(1), 2, Some(1), None, Outcome::Incomplete { reason: "r".into() }),
            )
            .unwrap();
            assert!(s.acknowledge(&key0).unwrap());
            assert!(!s.acknowledge(&key0).unwrap(), "second ack is a no-op");
            assert!(s.cancel(&idempotency_key("t1", 0)).unwrap());
        }
        let s = DurableState::open(dir.path(), 5).unwrap();
        assert_eq!((s.queue_len(), s.outbox_len()), (0, 0));
        assert!(s.knows(&key0), "acked key still known: a re-sent assignment is a duplicate");
        assert!(s.knows(&idempotency_key("t1", 0)));
    }

    #[test]
    fn corrupt_queue_file_is_a_typed_error() {
        let dir = tempfile::tempdir().unwrap();
        drop(DurableState::open(dir.path(), 0).unwrap());
        fs::write(dir.path().join("queue").join("00000000000000000001.json"), b"{oops").unwrap();
        assert!(matches!(DurableState::open(dir.path(), 0), Err(FleetError::Corrupt { .. })));
    }
}
