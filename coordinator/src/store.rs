//! The coordinator's SQLite store (WAL): plants, cells, sites, rounds, tasks, attempts, results, bundles.
//!
//! Task states: `pending` (waiting for a cell), `assigned` (an attempt offered or accepted), `done`
//! (a complete result), `incomplete` (an incomplete result: never redone without the manager).
//! Attempt states: `offered`, `accepted`, `refused`, `started`, `finished`, `superseded`.

use std::path::Path;

use rusqlite::{params, Connection, OptionalExtension};
use swab_common::proto::{
    idempotency_key, AgentStatus, BundleListing, Outcome, Refusal, ResultReport, Site, StoredResult,
    TaskAssignment, PROTO_VERSION,
};

/// Store errors.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("sqlite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("corrupt row in {table}: {detail}")]
    Corrupt { table: &'static str, detail: String },
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Invalid(String),
}

/// A task ready to be offered.
#[derive(Debug, Clone, PartialEq)]
pub struct PendingTask {
    pub task_id: String,
    pub round_id: String,
    pub plant: String,
    pub site: Site,
    pub tool_type: String,
    pub target_force_n: f64,
    pub plan: swab_common::plan::ZigzagSpec,
    pub min_bundle_version: Option<u64>,
    pub next_attempt: u32,
}

impl PendingTask {
    pub fn assignment(&self, cell: &str) -> TaskAssignment {
        TaskAssignment {
            proto: PROTO_VERSION,
            task_id: self.task_id.clone(),
            attempt: self.next_attempt,
            idempotency_key: idempotency_key(&self.task_id, self.next_attempt),
            round_id: self.round_id.clone(),
            plant: self.plant.clone(),
            cell: cell.to_string(),
            site: self.site.clone(),
            plan: self.plan.clone(),
            target_force_n: self.target_force_n,
            tool_type: self.tool_type.clone(),
            min_bundle_version: self.min_bundle_version,
        }
    }
}

/// A cell as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct CellRow {
    pub plant: String,
    pub cell: String,
    pub live: bool,
    pub status: Option<AgentStatus>,
    pub open_attempts: usize,
}

/// A stored bundle envelope.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleRow {
    pub listing: BundleListing,
    pub envelope: Vec<u8>,
}

pub struct Store {
    conn: Connection,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS plants (id TEXT PRIMARY KEY);
CREATE TABLE IF NOT EXISTS cells (
  plant TEXT NOT NULL REFERENCES plants(id), id TEXT NOT NULL, live INTEGER NOT NULL DEFAULT 0,
  status TEXT, PRIMARY KEY (plant, id));
CREATE TABLE IF NOT EXISTS sites (
  plant TEXT NOT NULL REFERENCES plants(id), id TEXT NOT NULL,
  zone INTEGER NOT NULL CHECK (zone BETWEEN 1 AND 4), location TEXT NOT NULL, area_cm2 REAL NOT NULL,
  PRIMARY KEY (plant, id));
CREATE TABLE IF NOT EXISTS rounds (id TEXT PRIMARY KEY, created_ms INTEGER NOT NULL, request TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tasks (
  id TEXT PRIMARY KEY, round_id TEXT NOT NULL REFERENCES rounds(id), plant TEXT NOT NULL, site_id TEXT NOT NULL,
  tool_type TEXT NOT NULL, target_force_n REAL NOT NULL, plan TEXT NOT NULL, min_bundle_version INTEGER,
  state TEXT NOT NULL, attempts INTEGER NOT NULL DEFAULT 0);
CREATE INDEX IF NOT EXISTS tasks_state ON tasks(state);
CREATE TABLE IF NOT EXISTS attempts (
  idempotency_key TEXT PRIMARY KEY, task_id TEXT NOT NULL REFERENCES tasks(id), attempt INTEGER NOT NULL,
  plant TEXT NOT NULL, cell TEXT NOT NULL, state TEXT NOT NULL, refusal TEXT, created_ms INTEGER NOT NULL);
CREATE INDEX IF NOT EXISTS attempts_cell ON attempts(plant, cell, state);
CREATE TABLE IF NOT EXISTS results (
  idempotency_key TEXT PRIMARY KEY, task_id TEXT NOT NULL, attempt INTEGER NOT NULL, round_id TEXT NOT NULL,
  plant TEXT NOT NULL, cell TEXT NOT NULL, site_id TEXT NOT NULL, sample_id TEXT NOT NULL, complete INTEGER NOT NULL,
  superseded INTEGER NOT NULL, report TEXT NOT NULL, received_ms INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS bundles (
  tool_type TEXT NOT NULL, version INTEGER NOT NULL, payload_sha256 TEXT NOT NULL, created_unix_s INTEGER NOT NULL,
  expires_unix_s INTEGER NOT NULL, envelope BLOB NOT NULL, promoted_ms INTEGER, PRIMARY KEY (tool_type, version));
CREATE TABLE IF NOT EXISTS bundle_runs (tool_type TEXT NOT NULL, version INTEGER NOT NULL, PRIMARY KEY (tool_type, version));
CREATE TABLE IF NOT EXISTS bundle_current (tool_type TEXT PRIMARY KEY, version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS learning_seen (idempotency_key TEXT PRIMARY KEY, received_ms INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS learning_pools (
  tool_type TEXT NOT NULL, lifting_sha256 TEXT NOT NULL, pool TEXT NOT NULL CHECK (pool IN ('train', 'held_out')),
  samples INTEGER NOT NULL, stats TEXT NOT NULL, PRIMARY KEY (tool_type, lifting_sha256, pool));
CREATE TABLE IF NOT EXISTS learning_refits (
  tool_type TEXT NOT NULL, lifting_sha256 TEXT NOT NULL, samples_at_refit INTEGER NOT NULL,
  PRIMARY KEY (tool_type, lifting_sha256));
CREATE TABLE IF NOT EXISTS rollouts (
  tool_type TEXT NOT NULL, version INTEGER NOT NULL, from_version INTEGER NOT NULL, plant TEXT NOT NULL,
  cell TEXT NOT NULL, state TEXT NOT NULL CHECK (state IN ('canary', 'promoted', 'rolled_back')),
  baseline_rmse_n REAL, started_ms INTEGER NOT NULL, decided_ms INTEGER, note TEXT NOT NULL DEFAULT '',
  PRIMARY KEY (tool_type, version));
";

fn corrupt(table: &'static str) -> impl Fn(serde_json::Error) -> StoreError {
    move |e| StoreError::Corrupt { table, detail: e.to_string() }
}

impl Store {
    /// Opens (or creates) the store file in WAL mode.
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let conn = Connection::open(path)?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        // FULL: a commit is on disk when it returns, so an acknowledged result survives a power cut.
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        conn.execute_batch(SCHEMA)?;
        Ok(Store { conn })
    }

    pub fn journal_mode(&self) -> Result<String, StoreError> {
        Ok(self.conn.query_row("PRAGMA journal_mode", [], |r| r.get(0))?)
    }

    fn ensure_plant(&self, plant: &str) -> Result<(), StoreError> {
        self.conn.execute("INSERT OR IGNORE INTO plants(id) VALUES (?1)", [plant])?;
        Ok(())
    }

    pub fn upsert_site(&self, plant: &str, site: &Site) -> Result<(), StoreError> {
        self.ensure_plant(plant)?;
        self.conn.execute(
            "INSERT INTO sites(plant, id, zone, location, area_cm2) VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT(plant, id) DO UPDATE SET zone = ?3, location = ?4, area_cm2 = ?5",
            params![plant, site.id, site.zone, site.location, site.area_cm2],
        )?;
        Ok(())
    }

    pub fn sites(&self, plant: &str, zone: Option<u8>) -> Result<Vec<Site>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT id, zone, location, area_cm2 FROM sites WHERE plant = ?1 AND (?2 IS NULL OR zone = ?2) ORDER BY id",
        )?;
        let rows = st.query_map(params![plant, zone], |r| {
            Ok(Site { id: r.get(0)?, zone: r.get(1)?, location: r.get(2)?, area_cm2: r.get(3)? })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    fn site(&self, plant: &str, id: &str) -> Result<Site, StoreError> {
        self.conn
            .query_row(
                "SELECT id, zone, location, area_cm2 FROM sites WHERE plant = ?1 AND id = ?2",
                [plant, id],
                |r| Ok(Site { id: r.get(0)?, zone: r.get(1)?, location: r.get(2)?, area_cm2: r.get(3)? }),
            )
            .optional()?
            .ok_or_else(|| StoreError::NotFound(format!("site {plant}/{id}")))
    }

    /// Creates a round and its tasks (one per site) in one transaction.
    #[allow(clippy::too_many_arguments)]
    pub fn create_round(
        &mut self,
        round_id: &str,
        request_json: &str,
        sites: &[(String, Site)],
        tool_type: &str,
        target_force_n: f64,
        plan: &swab_common::plan::ZigzagSpec,
        min_bundle_version: Option<u64>,
        now_ms: u64,
    ) -> Result<usize, StoreError> {
        let tx = self.conn.transaction()?;
        let exists: bool = tx
            .query_row("SELECT COUNT(*) FROM rounds WHERE id = ?1", [round_id], |r| r.get::<_, i64>(0))?
            > 0;
        if exists {
            return Err(StoreError::Invalid(format!("round {round_id} already exists")));
        }
        tx.execute(
            "INSERT INTO rounds(id, created_ms, request) VALUES (?1, ?2, ?3)",
            params![round_id, now_ms, request_json],
        )?;
        for (n, (plant, site)) in sites.iter().enumerate() {
            tx.execute(
                "INSERT INTO tasks(id, round_id, plant, site_id, tool_type, target_force_n, plan, min_bundle_version, state)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, 'pending')",
                params![
                    format!("{round_id}-{n:04}"),
                    round_id,
                    plant,
                    site.id,
                    tool_type,
                    target_force_n,
                    serde_json::to_string(plan).map_err(|e| StoreError::Invalid(format!("plan: {e}")))?,
                    min_bundle_version
                ],
            )?;
        }
        tx.commit()?;
        Ok(sites.len())
    }

    pub fn pending_tasks(&self) -> Result<Vec<PendingTask>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT id, round_id, plant, site_id, tool_type, target_force_n, plan, min_bundle_version, attempts
             FROM tasks WHERE state = 'pending' ORDER BY id",
        )?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, String>(3)?,
                    r.get::<_, String>(4)?,
                    r.get::<_, f64>(5)?,
                    r.get::<_, String>(6)?,
                    r.get::<_, Option<u64>>(7)?,
                    r.get::<_, u32>(8)?,
                ))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter()
            .map(
                |(
                    task_id,
                    round_id,
                    plant,
                    site_id,
                    tool_type,
                    target_force_n,
                    plan,
                    min_bundle_version,
                    attempts,
                )| {
                    Ok(PendingTask {
                        site: self.site(&plant, &site_id)?,
                        task_id,
                        round_id,
                        plant,
                        tool_type,
                        target_force_n,
                        plan: serde_json::from_str(&plan).map_err(corrupt("tasks"))?,
                        min_bundle_version,
                        next_attempt: attempts,
                    })
                },
            )
            .collect()
    }

    pub fn count_tasks(&self, state: &str) -> Result<usize, StoreError> {
        Ok(self
            .conn
            .query_row("SELECT COUNT(*) FROM tasks WHERE state = ?1", [state], |r| r.get::<_, i64>(0))?
            as usize)
    }

    /// Records an offer before it is sent (the attempt number is consumed), moving the task to `assigned`.
    pub fn record_offer(&mut self, task: &TaskAssignment, now_ms: u64) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        tx.execute(
            "INSERT INTO attempts(idempotency_key, task_id, attempt, plant, cell, state, created_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, 'offered', ?6)",
            params![task.idempotency_key, task.task_id, task.attempt, task.plant, task.cell, now_ms],
        )?;
        tx.execute(
            "UPDATE tasks SET state = 'assigned', attempts = ?2 WHERE id = ?1",
            params![task.task_id, task.attempt + 1],
        )?;
        tx.commit()?;
        Ok(())
    }

    pub fn record_accepted(&self, key: &str) -> Result<(), StoreError> {
        self.conn.execute(
            "UPDATE attempts SET state = 'accepted' WHERE idempotency_key = ?1 AND state = 'offered'",
            [key],
        )?;
        Ok(())
    }

    /// A refusal: the attempt is closed and the task waits for another cell.
    pub fn record_refused(&mut self, key: &str, refusal: &Refusal) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        let reason = serde_json::to_string(refusal).map_err(corrupt("attempts"))?;
        tx.execute(
            "UPDATE attempts SET state = 'refused', refusal = ?2 WHERE idempotency_key = ?1 AND state = 'offered'",
            params![key, reason],
        )?;
        tx.execute(
            "UPDATE tasks SET state = 'pending' WHERE state = 'assigned'
             AND id = (SELECT task_id FROM attempts WHERE idempotency_key = ?1)",
            [key],
        )?;
        tx.commit()?;
        Ok(())
    }

    /// The cell said (in its status) that this attempt is in flight.
    pub fn record_started(
        &self,
        plant: &str,
        cell: &str,
        task_id: &str,
        attempt: u32,
    ) -> Result<(), StoreError> {
        self.conn.execute(
            "UPDATE attempts SET state = 'started' WHERE idempotency_key = ?1 AND plant = ?2 AND cell = ?3
             AND state IN ('offered', 'accepted')",
            params![idempotency_key(task_id, attempt), plant, cell],
        )?;
        Ok(())
    }

    /// Stores a result once; returns whether it was new. Committed before it returns (ack only after this).
    pub fn ingest_result(&mut self, r: &ResultReport, now_ms: u64) -> Result<bool, StoreError> {
        let tx = self.conn.transaction()?;
        let known: i64 = tx.query_row(
            "SELECT COUNT(*) FROM results WHERE idempotency_key = ?1",
            [&r.idempotency_key],
            |x| x.get(0),
        )?;
        if known > 0 {
            return Ok(false);
        }
        let attempt_state: Option<String> = tx
            .query_row("SELECT state FROM attempts WHERE idempotency_key = ?1", [&r.idempotency_key], |x| {
                x.get(0)
            })
            .optional()?;
        let Some(attempt_state) = attempt_state else {
            return Err(StoreError::NotFound(format!("no attempt {} was dispatched", r.idempotency_key)));
        };
        let superseded = attempt_state == "superseded";
        let complete = matches!(r.outcome, Outcome::Complete);
        tx.execute(
            "INSERT INTO results(idempotency_key, task_id, attempt, round_id, plant, cell, site_id, sample_id, complete,
             superseded, report, received_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)",
            params![
                r.idempotency_key,
                r.task_id,
                r.attempt,
                r.round_id,
                r.plant,
                r.cell,
                r.site_id,
                r.sample_id,
                complete,
                superseded,
                serde_json::to_string(r).map_err(corrupt("results"))?,
                now_ms
            ],
        )?;
        tx.execute(
            "UPDATE attempts SET state = 'finished' WHERE idempotency_key = ?1",
            [&r.idempotency_key],
        )?;
        if !superseded {
            tx.execute(
                "UPDATE tasks SET state = ?2 WHERE id = ?1",
                params![r.task_id, if complete { "done" } else { "incomplete" }],
            )?;
        }
        tx.commit()?;
        Ok(true)
    }

    pub fn results(&self, round_id: Option<&str>) -> Result<Vec<StoredResult>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT report, superseded, received_ms FROM results WHERE (?1 IS NULL OR round_id = ?1) ORDER BY task_id, attempt",
        )?;
        let rows = st
            .query_map(params![round_id], |r| {
                Ok((r.get::<_, String>(0)?, r.get::<_, bool>(1)?, r.get::<_, u64>(2)?))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter()
            .map(|(json, superseded, received_at_ms)| {
                Ok(StoredResult {
                    report: serde_json::from_str(&json).map_err(corrupt("results"))?,
                    superseded,
                    received_at_ms,
                })
            })
            .collect()
    }

    pub fn set_live(&self, plant: &str, cell: &str, live: bool) -> Result<(), StoreError> {
        self.ensure_plant(plant)?;
        self.conn.execute(
            "INSERT INTO cells(plant, id, live) VALUES (?1, ?2, ?3) ON CONFLICT(plant, id) DO UPDATE SET live = ?3",
            params![plant, cell, live],
        )?;
        Ok(())
    }

    /// Marks every cell not live (at start: liveliness is re-learned from the tokens present).
    pub fn reset_liveness(&self) -> Result<(), StoreError> {
        self.conn.execute("UPDATE cells SET live = 0", [])?;
        Ok(())
    }

    pub fn set_status(&self, status: &AgentStatus) -> Result<(), StoreError> {
        self.ensure_plant(&status.plant)?;
        let json = serde_json::to_string(status).map_err(corrupt("cells"))?;
        self.conn.execute(
            "INSERT INTO cells(plant, id, live, status) VALUES (?1, ?2, 0, ?3) ON CONFLICT(plant, id) DO UPDATE SET status = ?3",
            params![status.plant, status.cell, json],
        )?;
        if let Some(b) = &status.bundle {
            self.conn.execute(
                "INSERT OR IGNORE INTO bundle_runs(tool_type, version) VALUES (?1, ?2)",
                params![b.tool_type, b.version],
            )?;
        }
        Ok(())
    }

    pub fn cells(&self) -> Result<Vec<CellRow>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT c.plant, c.id, c.live, c.status,
               (SELECT COUNT(*) FROM attempts a WHERE a.plant = c.plant AND a.cell = c.id
                AND a.state IN ('offered', 'accepted', 'started'))
             FROM cells c ORDER BY c.plant, c.id",
        )?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, bool>(2)?,
                    r.get::<_, Option<String>>(3)?,
                    r.get::<_, i64>(4)?,
                ))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter()
            .map(|(plant, cell, live, status, open)| {
                Ok(CellRow {
                    plant,
                    cell,
                    live,
                    status: status.map(|s| serde_json::from_str(&s)).transpose().map_err(corrupt("cells"))?,
                    open_attempts: open as usize,
                })
            })
            .collect()
    }

    /// Open (offered or accepted, not started) attempts of a cell: candidates for re-dispatch.
    pub fn unstarted_attempts(&self, plant: &str, cell: &str) -> Result<Vec<(String, String)>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT idempotency_key, task_id FROM attempts WHERE plant = ?1 AND cell = ?2 AND state IN ('offered', 'accepted')",
        )?;
        let rows = st.query_map([plant, cell], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// (plant, site id, tool type) of a task.
    pub fn task_target(&self, task_id: &str) -> Result<(String, String, String), StoreError> {
        self.conn
            .query_row("SELECT plant, site_id, tool_type FROM tasks WHERE id = ?1", [task_id], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .optional()?
            .ok_or_else(|| StoreError::NotFound(format!("task {task_id}")))
    }

    /// Supersedes an unstarted attempt and puts its task back to `pending`.
    pub fn supersede(&mut self, key: &str) -> Result<bool, StoreError> {
        let tx = self.conn.transaction()?;
        let n = tx.execute(
            "UPDATE attempts SET state = 'superseded' WHERE idempotency_key = ?1 AND state IN ('offered', 'accepted')",
            [key],
        )?;
        if n > 0 {
            tx.execute(
                "UPDATE tasks SET state = 'pending' WHERE state = 'assigned'
                 AND id = (SELECT task_id FROM attempts WHERE idempotency_key = ?1)",
                [key],
            )?;
        }
        tx.commit()?;
        Ok(n > 0)
    }

    /// The plant manager's retry: the named tasks, plus every incomplete task of `round_id`, go back to
    /// pending (the next offer is a new attempt). All or nothing: an unknown task, or one that is not
    /// incomplete, refuses the whole request and changes nothing. Returns the retried task ids.
    pub fn retry_incomplete(
        &mut self,
        round_id: Option<&str>,
        task_ids: &[String],
    ) -> Result<Vec<String>, StoreError> {
        let tx = self.conn.transaction()?;
        let mut ids: Vec<String> = Vec::new();
        if let Some(round) = round_id {
            let known: i64 =
                tx.query_row("SELECT COUNT(*) FROM rounds WHERE id = ?1", [round], |r| r.get(0))?;
            if known == 0 {
                return Err(StoreError::NotFound(format!("no round {round}")));
            }
            let mut st =
                tx.prepare("SELECT id FROM tasks WHERE round_id = ?1 AND state = 'incomplete' ORDER BY id")?;
            ids.extend(st.query_map([round], |r| r.get::<_, String>(0))?.collect::<Result<Vec<_>, _>>()?);
        }
        for id in task_ids {
            let state: Option<String> =
                tx.query_row("SELECT state FROM tasks WHERE id = ?1", [id], |r| r.get(0)).optional()?;
            match state.as_deref() {
                None => return Err(StoreError::NotFound(format!("no task {id}"))),
                Some("incomplete") => {
                    if !ids.contains(id) {
                        ids.push(id.clone());
                    }
                }
                Some(other) => {
                    return Err(StoreError::Invalid(format!(
                        "task {id} is {other}, not incomplete: only a swab cut short can be retried"
                    )))
                }
            }
        }
        for id in &ids {
            tx.execute("UPDATE tasks SET state = 'pending' WHERE id = ?1 AND state = 'incomplete'", [id])?;
        }
        tx.commit()?;
        Ok(ids)
    }

    /// Which of these keys (queued on a cell) were superseded.
    pub fn superseded_among(&self, keys: &[String]) -> Result<Vec<String>, StoreError> {
        let mut out = Vec::new();
        let mut st = self.conn.prepare("SELECT state FROM attempts WHERE idempotency_key = ?1")?;
        for k in keys {
            let state: Option<String> = st.query_row([k], |r| r.get(0)).optional()?;
            if state.as_deref() == Some("superseded") {
                out.push(k.clone());
            }
        }
        Ok(out)
    }

    pub fn add_bundle(&self, listing: &BundleListing, envelope: &[u8]) -> Result<(), StoreError> {
        let n = self.conn.execute(
            "INSERT OR IGNORE INTO bundles(tool_type, version, payload_sha256, created_unix_s, expires_unix_s, envelope)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![listing.tool_type, listing.version, listing.payload_sha256, listing.created_unix_s, listing.expires_unix_s, envelope],
        )?;
        if n == 0 {
            return Err(StoreError::Invalid(format!(
                "bundle {} v{} already stored",
                listing.tool_type, listing.version
            )));
        }
        Ok(())
    }

    pub fn promote(&mut self, tool_type: &str, version: u64, now_ms: u64) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        let n = tx.execute(
            "UPDATE bundles SET promoted_ms = ?3 WHERE tool_type = ?1 AND version = ?2",
            params![tool_type, version, now_ms],
        )?;
        if n == 0 {
            return Err(StoreError::NotFound(format!("no bundle {tool_type} v{version}")));
        }
        tx.execute(
            "INSERT INTO bundle_current(tool_type, version) VALUES (?1, ?2) ON CONFLICT(tool_type) DO UPDATE SET version = ?2",
            params![tool_type, version],
        )?;
        tx.commit()?;
        Ok(())
    }

    pub fn bundles(&self) -> Result<Vec<BundleRow>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT b.tool_type, b.version, b.payload_sha256, b.created_unix_s, b.expires_unix_s, b.envelope,
               (SELECT COUNT(*) FROM bundle_current c WHERE c.tool_type = b.tool_type AND c.version = b.version), b.promoted_ms
             FROM bundles b ORDER BY b.tool_type, b.version",
        )?;
        let rows = st.query_map([], |r| {
            Ok(BundleRow {
                listing: BundleListing {
                    tool_type: r.get(0)?,
                    version: r.get(1)?,
                    payload_sha256: r.get(2)?,
                    created_unix_s: r.get(3)?,
                    expires_unix_s: r.get(4)?,
                    current: r.get::<_, i64>(6)? > 0,
                },
                envelope: r.get(5)?,
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Bundles once promoted and reported running by at least one cell, newest promotion first.
    pub fn promotion_history(&self, tool_type: &str) -> Result<Vec<u64>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT b.version FROM bundles b JOIN bundle_runs r ON r.tool_type = b.tool_type AND r.version = b.version
             WHERE b.tool_type = ?1 AND b.promoted_ms IS NOT NULL ORDER BY b.promoted_ms DESC, b.version DESC",
        )?;
        let rows = st.query_map([tool_type], |r| r.get(0))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    pub fn current_bundle(&self, tool_type: &str) -> Result<Option<BundleRow>, StoreError> {
        let v: Option<u64> = self
            .conn
            .query_row("SELECT version FROM bundle_current WHERE tool_type = ?1", [tool_type], |r| r.get(0))
            .optional()?;
        Ok(v.and_then(|v| {
            self.bundles()
                .ok()?
                .into_iter()
                .find(|b| b.listing.tool_type == tool_type && b.listing.version == v)
        }))
    }

    pub fn current_bundles(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let mut st = self.conn.prepare("SELECT tool_type, version FROM bundle_current ORDER BY tool_type")?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    pub fn max_bundle_version(&self, tool_type: &str) -> Result<u64, StoreError> {
        Ok(self.conn.query_row(
            "SELECT COALESCE(MAX(version), 0) FROM bundles WHERE tool_type = ?1",
            [tool_type],
            |r| r.get(0),
        )?)
    }
}

/// A rollout row.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutRow {
    pub tool_type: String,
    pub version: u64,
    pub from_version: u64,
    pub plant: String,
    pub cell: String,
    pub state: String,
    pub baseline_rmse_n: Option<f64>,
    pub note: String,
}

/// Fleet learning and rollouts.
impl Store {
    /// Merges one swab's statistics into a pool, once per attempt: false when this attempt was seen before.
    /// `merge(old, new)` returns the merged JSON and its sample count.
    pub fn merge_learning(
        &mut self,
        idempotency_key: &str,
        tool_type: &str,
        lifting_sha256: &str,
        pool: &str,
        now_ms: u64,
        merge: impl FnOnce(Option<&str>) -> Result<(String, u64), String>,
    ) -> Result<bool, StoreError> {
        let tx = self.conn.transaction()?;
        let fresh = tx.execute(
            "INSERT OR IGNORE INTO learning_seen(idempotency_key, received_ms) VALUES (?1, ?2)",
            params![idempotency_key, now_ms],
        )? == 1;
        if !fresh {
            return Ok(false);
        }
        let old: Option<String> = tx
            .query_row(
                "SELECT stats FROM learning_pools WHERE tool_type = ?1 AND lifting_sha256 = ?2 AND pool = ?3",
                params![tool_type, lifting_sha256, pool],
                |r| r.get(0),
            )
            .optional()?;
        let (stats, samples) = merge(old.as_deref()).map_err(StoreError::Invalid)?;
        tx.execute(
            "INSERT INTO learning_pools(tool_type, lifting_sha256, pool, samples, stats) VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT(tool_type, lifting_sha256, pool) DO UPDATE SET samples = ?4, stats = ?5",
            params![tool_type, lifting_sha256, pool, samples, stats],
        )?;
        tx.commit()?;
        Ok(true)
    }

    /// A pool's statistics (JSON) and sample count.
    pub fn learning_pool(
        &self,
        tool_type: &str,
        lifting_sha256: &str,
        pool: &str,
    ) -> Result<Option<(String, u64)>, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT stats, samples FROM learning_pools WHERE tool_type = ?1 AND lifting_sha256 = ?2 AND pool = ?3",
                params![tool_type, lifting_sha256, pool],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()?)
    }

    /// Training samples the last refit of this pool used (0 before the first).
    pub fn samples_at_refit(&self, tool_type: &str, lifting_sha256: &str) -> Result<u64, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT samples_at_refit FROM learning_refits WHERE tool_type = ?1 AND lifting_sha256 = ?2",
                params![tool_type, lifting_sha256],
                |r| r.get(0),
            )
            .optional()?
            .unwrap_or(0))
    }

    pub fn set_samples_at_refit(
        &self,
        tool_type: &str,
        lifting_sha256: &str,
        samples: u64,
    ) -> Result<(), StoreError> {
        self.conn.execute(
            "INSERT INTO learning_refits(tool_type, lifting_sha256, samples_at_refit) VALUES (?1, ?2, ?3)
             ON CONFLICT(tool_type, lifting_sha256) DO UPDATE SET samples_at_refit = ?3",
            params![tool_type, lifting_sha256, samples],
        )?;
        Ok(())
    }

    /// Stores a refitted bundle and starts its canary on one cell, in one transaction.
    pub fn start_canary(
        &mut self,
        listing: &BundleListing,
        envelope: &[u8],
        from_version: u64,
        canary: (&str, &str),
        baseline_rmse_n: Option<f64>,
        now_ms: u64,
    ) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        tx.execute(
            "INSERT INTO bundles(tool_type, version, payload_sha256, created_unix_s, expires_unix_s, envelope)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![listing.tool_type, listing.version, listing.payload_sha256, listing.created_unix_s, listing.expires_unix_s, envelope],
        )?;
        tx.execute(
            "INSERT INTO rollouts(tool_type, version, from_version, plant, cell, state, baseline_rmse_n, started_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, 'canary', ?6, ?7)",
            params![listing.tool_type, listing.version, from_version, canary.0, canary.1, baseline_rmse_n, now_ms],
        )?;
        tx.commit()?;
        Ok(())
    }

    /// Ends a canary: `promoted` or `rolled_back`, with the reason.
    pub fn decide_rollout(
        &self,
        tool_type: &str,
        version: u64,
        state: &str,
        note: &str,
        now_ms: u64,
    ) -> Result<(), StoreError> {
        self.conn.execute(
            "UPDATE rollouts SET state = ?3, note = ?4, decided_ms = ?5 WHERE tool_type = ?1 AND version = ?2",
            params![tool_type, version, state, note, now_ms],
        )?;
        Ok(())
    }

    /// The running canary of a tool type, if any.
    pub fn active_canary(&self, tool_type: &str) -> Result<Option<RolloutRow>, StoreError> {
        Ok(self.rollouts()?.into_iter().find(|r| r.tool_type == tool_type && r.state == "canary"))
    }

    /// Every rollout, newest first.
    pub fn rollouts(&self) -> Result<Vec<RolloutRow>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT tool_type, version, from_version, plant, cell, state, baseline_rmse_n, note FROM rollouts
             ORDER BY started_ms DESC, version DESC",
        )?;
        let rows = st.query_map([], |r| {
            Ok(RolloutRow {
                tool_type: r.get(0)?,
                version: r.get(1)?,
                from_version: r.get(2)?,
                plant: r.get(3)?,
                cell: r.get(4)?,
                state: r.get(5)?,
                baseline_rmse_n: r.get(6)?,
                note: r.get(7)?,
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Force RMSE of complete, non-superseded results run with `version` of a tool type, newest first
    /// (optionally only one cell's, or every cell but one), at most `limit`.
    pub fn recent_rmse(
        &self,
        tool_type: &str,
        version: u64,
        cell: Option<(&str, &str)>,
        exclude: Option<(&str, &str)>,
        limit: usize,
    ) -> Result<Vec<f64>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT r.report, r.plant, r.cell FROM results r JOIN tasks t ON t.id = r.task_id
             WHERE t.tool_type = ?1 AND r.complete = 1 AND r.superseded = 0 ORDER BY r.received_ms DESC",
        )?;
        let rows = st
            .query_map([tool_type], |r| {
                Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?, r.get::<_, String>(2)?))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        let mut out = Vec::new();
        for (json, plant, c) in rows {
            if cell.is_some_and(|(p, x)| (p, x) != (plant.as_str(), c.as_str()))
                || exclude.is_some_and(|(p, x)| (p, x) == (plant.as_str(), c.as_str()))
            {
                continue;
            }
            let report: ResultReport = serde_json::from_str(&json).map_err(corrupt("results"))?;
            if report.bundle_version != Some(version) {
                continue;
            }
            if let Some(m) = report.metrics {
                out.push(m.force_rmse_n);
                if out.len() >= limit {
                    break;
                }
            }
        }
        Ok(out)
    }

    /// Canary results so far: (complete force RMSEs, incomplete reasons) of one cell with one version.
    pub fn canary_results(
        &self,
        tool_type: &str,
        version: u64,
        plant: &str,
        cell: &str,
    ) -> Result<(Vec<f64>, Vec<String>), StoreError> {
        let mut st = self.conn.prepare(
            "SELECT r.report FROM results r JOIN tasks t ON t.id = r.task_id
             WHERE t.tool_type = ?1 AND r.plant = ?2 AND r.cell = ?3 ORDER BY r.received_ms",
        )?;
        let rows = st
            .query_map(params![tool_type, plant, cell], |r| r.get::<_, String>(0))?
            .collect::<Result<Vec<_>, _>>()?;
        let (mut ok, mut bad) = (Vec::new(), Vec::new());
        for json in rows {
            let report: ResultReport = serde_json::from_str(&json).map_err(corrupt("results"))?;
            if report.bundle_version != Some(version) {
                continue;
            }
            match (&report.outcome, &report.metrics) {
                (Outcome::Complete, Some(m)) => ok.push(m.force_rmse_n),
                (Outcome::Incomplete { reason }, _) => bad.push(reason.clone()),
                _ => {}
            }
        }
        Ok((ok, bad))
    }

    /// The tool type of a task.
    pub fn task_tool_type(&self, task_id: &str) -> Result<Option<String>, StoreError> {
        Ok(self
            .conn
            .query_row("SELECT tool_type FROM tasks WHERE id = ?1", [task_id], |r| r.get(0))
            .optional()?)
    }

    /// A stored bundle's envelope.
    pub fn bundle_envelope(&self, tool_type: &str, version: u64) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT envelope FROM bundles WHERE tool_type = ?1 AND version = ?2",
                params![tool_type, version],
                |r| r.get(0),
            )
            .optional()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use swab_common::proto::{ResultMetrics, PROTO_VERSION};

    fn site(id: &str, zone: u8) -> Site {
        Site { id: id.into(), zone, location: "line 1".into(), area_cm2: 100.0 }
    }

    fn report(t: &TaskAssignment, complete: bool) -> ResultReport {
        ResultReport {
            proto: PROTO_VERSION,
            task_id: t.task_id.clone(),
            attempt: t.attempt,
            idempotency_key: t.idempotency_key.clone(),
            round_id: t.round_id.clone(),
            plant: t.plant.clone(),
            cell: t.cell.clone(),
            site_id: t.site.id.clone(),
            sample_id: "x".into(),
            bundle_version: Some(1),
            started_at_ms: Some(1),
            finished_at_ms: 2,
            metrics: Some(ResultMetrics {
                coverage_pct: 97.0,
                force_rmse_n: 0.2,
                centroid_error_mm: 1.5,
                fuzzy_en: 0.3,
                duration_s: 95.0,
            }),
            outcome: if complete {
                Outcome::Complete
            } else {
                Outcome::Incomplete { reason: "fault".into() }
            },
        }
    }

    #[test]
    fn round_offer_ingest_is_idempotent_and_survives_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.db");
        let t0;
        {
            let mut s = Store::open(&path).unwrap();
            assert_eq!(s.journal_mode().unwrap(), "wal");
            s.upsert_site("p1", &site("a", 1)).unwrap();
            s.upsert_site("p1", &site("b", 3)).unwrap();
            assert_eq!(s.sites("p1", Some(3)).unwrap(), vec![site("b", 3)]);
            let sites: Vec<_> =
                s.sites("p1", None).unwrap().into_iter().map(|x| ("p1".to_string(), x)).collect();
            let n = s
                .create_round(
                    "r1",
                    "{}",
                    &sites,
                    "sponge",
                    8.0,
                    &swab_common::plan::ZigzagSpec::default(),
                    None,
                    0,
                )
                .unwrap();
            assert_eq!(n, 2);
            assert!(matches!(
                s.create_round(
                    "r1",
                    "{}",
                    &sites,
                    "sponge",
                    8.0,
                    &swab_common::plan::ZigzagSpec::default(),
                    None,
                    0
                ),
                Err(StoreError::Invalid(_))
            ));
            let pending = s.pending_tasks().unwrap();
            assert_eq!(pending.len(), 2);
            t0 = pending[0].assignment("c1");
            s.record_offer(&t0, 1).unwrap();
            s.record_accepted(&t0.idempotency_key).unwrap();
            assert_eq!(s.pending_tasks().unwrap().len(), 1);
            assert!(s.ingest_result(&report(&t0, true), 5).unwrap());
            assert!(!s.ingest_result(&report(&t0, true), 6).unwrap(), "the same result twice is stored once");
        }
        let s = Store::open(&path).unwrap();
        assert_eq!(s.results(Some("r1")).unwrap().len(), 1);
        assert_eq!(s.count_tasks("done").unwrap(), 1);
        assert_eq!(s.count_tasks("pending").unwrap(), 1);
    }

    #[test]
    fn refusal_and_supersede_return_the_task_to_pending_and_unknown_results_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(&dir.path().join("c.db")).unwrap();
        s.upsert_site("p1", &site("a", 1)).unwrap();
        s.create_round(
            "r1",
            "{}",
            &[("p1".into(), site("a", 1))],
            "sponge",
            8.0,
            &swab_common::plan::ZigzagSpec::default(),
            None,
            0,
        )
        .unwrap();
        let t = s.pending_tasks().unwrap()[0].assignment("c1");
        s.record_offer(&t, 1).unwrap();
        s.record_refused(&t.idempotency_key, &Refusal::Busy { queue_len: 4, capacity: 4 }).unwrap();
        let again = s.pending_tasks().unwrap();
        assert_eq!(again[0].next_attempt, 1, "a new offer gets a new attempt number");
        let t1 = again[0].assignment("c2");
        s.record_offer(&t1, 2).unwrap();
        s.record_accepted(&t1.idempotency_key).unwrap();
        assert_eq!(s.unstarted_attempts("p1", "c2").unwrap().len(), 1);
        assert!(s.supersede(&t1.idempotency_key).unwrap());
        assert_eq!(
            s.superseded_among(&[t1.idempotency_key.clone(), "nope#0".into()]).unwrap(),
            vec![t1.idempotency_key.clone()]
        );
        assert_eq!(s.pending_tasks().unwrap().len(), 1);
        // The superseded attempt's late result is kept, flagged, and does not close the task.
        assert!(s.ingest_result(&report(&t1, true), 3).unwrap());
        assert!(s.results(None).unwrap()[0].superseded);
        assert_eq!(s.count_tasks("pending").unwrap(), 1);
        let mut stray = report(&t1, true);
        stray.task_id = "r1-9999".into();
        stray.idempotency_key = idempotency_key("r1-9999", 0);
        stray.attempt = 0;
        assert!(matches!(s.ingest_result(&stray, 4), Err(StoreError::NotFound(_))));
    }
}
