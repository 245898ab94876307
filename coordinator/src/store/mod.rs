//! The coordinator's SQLite store (WAL): plants, cells, sites, rounds, tasks, attempts, results, bundles,
//! learning pools and rollouts. One file per table family: [`cells`] (plants, cells, sites), [`enrolment`]
//! (the cells' and operators' public keys, the audit trail), [`tasks`] (rounds, tasks, attempts), [`results`],
//! [`samples`] (sample records, lab results, site histories), [`bundles`], [`rollouts`] (refits and
//! canaries), [`pools`] (the learning pools, compact, merged in memory); [`states`] holds the typed state
//! columns.

/// A struct from a row's columns taken in its fields' order: `from_row!(r => Row { a, b })` reads column 0
/// into `a` and column 1 into `b` (struct fields are evaluated in the order written).
macro_rules! from_row {
    ($r:expr => $ty:ident { $($field:ident),+ $(,)? }) => {{
        let mut column = 0usize..;
        $ty { $($field: $r.get(column.next().unwrap_or_default())?),+ }
    }};
}

mod bundles;
mod cells;
mod enrolment;
mod pools;
mod results;
mod rollouts;
mod samples;
#[cfg(test)]
mod samples_tests;
mod states;
mod tasks;
#[cfg(test)]
mod tests;
mod views;

use std::path::Path;

use rusqlite::{params, Connection};
use swab_common::proto::BundleListing;

pub use bundles::{BundleRow, ServedEnvelope};
pub use cells::CellRow;
pub use enrolment::{Enrolment, Operator};
pub use pools::{CurrentSet, CHECKPOINT_EVERY};
pub use rollouts::RolloutRow;
pub use samples::SampleFilter;
pub use states::{AttemptState, Pool, RolloutState, TaskState};
pub use tasks::PendingTask;
pub use views::RoundTask;

/// Store errors.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("sqlite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("corrupt row in {table}: {source}")]
    Corrupt {
        table: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error("{what} does not encode as JSON: {source}")]
    Encode {
        what: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Invalid(String),
}

pub struct Store {
    conn: Connection,
    learning: pools::LearningCache,
    /// Envelopes read once (a stored envelope never changes): every cell's bundle query is served from here.
    envelopes: bundles::EnvelopeCache,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS plants (id TEXT PRIMARY KEY);
CREATE TABLE IF NOT EXISTS cells (
  plant TEXT NOT NULL REFERENCES plants(id), id TEXT NOT NULL, live INTEGER NOT NULL DEFAULT 0,
  status TEXT, PRIMARY KEY (plant, id));
CREATE TABLE IF NOT EXISTS enrolled_cells (
  plant TEXT NOT NULL, cell TEXT NOT NULL, public_key TEXT NOT NULL, enrolled_ms INTEGER NOT NULL,
  note TEXT NOT NULL DEFAULT '', PRIMARY KEY (plant, cell));
CREATE TABLE IF NOT EXISTS operators (
  name TEXT PRIMARY KEY, public_key TEXT NOT NULL UNIQUE, enrolled_ms INTEGER NOT NULL, note TEXT NOT NULL DEFAULT '');
CREATE TABLE IF NOT EXISTS audit (
  id INTEGER PRIMARY KEY AUTOINCREMENT, at_ms INTEGER NOT NULL, operator TEXT NOT NULL, action TEXT NOT NULL,
  detail TEXT NOT NULL);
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
CREATE TABLE IF NOT EXISTS learning_swabs (
  id INTEGER PRIMARY KEY AUTOINCREMENT, tool_type TEXT NOT NULL, lifting_sha256 TEXT NOT NULL,
  pool TEXT NOT NULL CHECK (pool IN ('train', 'held_out')), stats BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS learning_checkpoints (
  tool_type TEXT NOT NULL, lifting_sha256 TEXT NOT NULL, pool TEXT NOT NULL CHECK (pool IN ('train', 'held_out')),
  samples INTEGER NOT NULL, through_id INTEGER NOT NULL, stats BLOB NOT NULL,
  PRIMARY KEY (tool_type, lifting_sha256, pool));
CREATE TABLE IF NOT EXISTS learning_refits (
  tool_type TEXT NOT NULL, lifting_sha256 TEXT NOT NULL, samples_at_refit INTEGER NOT NULL,
  PRIMARY KEY (tool_type, lifting_sha256));
CREATE TABLE IF NOT EXISTS rollouts (
  tool_type TEXT NOT NULL, version INTEGER NOT NULL, from_version INTEGER NOT NULL, plant TEXT NOT NULL,
  cell TEXT NOT NULL, state TEXT NOT NULL CHECK (state IN ('canary', 'promoted', 'rolled_back')),
  baseline_rmse_n REAL, started_ms INTEGER NOT NULL, decided_ms INTEGER, note TEXT NOT NULL DEFAULT '',
  PRIMARY KEY (tool_type, version));
CREATE TABLE IF NOT EXISTS rollout_pools (
  tool_type TEXT NOT NULL, version INTEGER NOT NULL, train_samples INTEGER NOT NULL,
  PRIMARY KEY (tool_type, version));
CREATE INDEX IF NOT EXISTS results_sample ON results(sample_id);
CREATE INDEX IF NOT EXISTS results_site ON results(plant, site_id);
CREATE TABLE IF NOT EXISTS lab_results (
  id INTEGER PRIMARY KEY AUTOINCREMENT, sample_id TEXT NOT NULL,
  verdict TEXT NOT NULL CHECK (verdict IN ('positive', 'negative')), organism TEXT NOT NULL,
  note TEXT NOT NULL DEFAULT '', entered_by TEXT NOT NULL, entered_ms INTEGER NOT NULL);
CREATE INDEX IF NOT EXISTS lab_results_sample ON lab_results(sample_id);
";

fn corrupt(table: &'static str) -> impl Fn(serde_json::Error) -> StoreError {
    move |source| StoreError::Corrupt { table, source }
}

fn encode(what: &'static str) -> impl Fn(serde_json::Error) -> StoreError {
    move |source| StoreError::Encode { what, source }
}

/// Inserts a bundle row; `Ok(false)` when that tool type and version is already stored.
fn insert_bundle(conn: &Connection, listing: &BundleListing, envelope: &[u8]) -> Result<bool, StoreError> {
    let n = conn.execute(
        "INSERT OR IGNORE INTO bundles(tool_type, version, payload_sha256, created_unix_s, expires_unix_s, envelope)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
        params![
            listing.tool_type,
            listing.version,
            listing.payload_sha256,
            listing.created_unix_s,
            listing.expires_unix_s,
            envelope
        ],
    )?;
    Ok(n > 0)
}

/// Columns added since the first schema, added to an older store on open.
const ADDED_COLUMNS: [(&str, &str, &str); 5] = [
    ("tasks", "reason", "TEXT"),
    ("tasks", "changed_ms", "INTEGER"),
    ("rounds", "cancel_reason", "TEXT"),
    ("rounds", "cancelled_ms", "INTEGER"),
    ("rounds", "dispatched_by", "TEXT"),
];

fn migrate(conn: &Connection) -> Result<(), StoreError> {
    for (table, column, ty) in ADDED_COLUMNS {
        let mut st =
            conn.prepare(&format!("SELECT COUNT(*) FROM pragma_table_info('{table}') WHERE name = ?1"))?;
        let present: i64 = st.query_row([column], |r| r.get(0))?;
        if present == 0 {
            conn.execute_batch(&format!("ALTER TABLE {table} ADD COLUMN {column} {ty}"))?;
        }
    }
    Ok(())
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
        migrate(&conn)?;
        Ok(Store { conn, learning: pools::LearningCache::default(), envelopes: Default::default() })
    }

    /// Runs `f` in one transaction committed at `synchronous = NORMAL` (durable against the process's death,
    /// not a power cut), for what needs no fsync of its own; every other commit stays at FULL, which is
    /// restored even when `f` fails.
    fn unsynced<T>(&self, f: impl FnOnce(&Connection) -> rusqlite::Result<T>) -> Result<T, StoreError> {
        self.conn.pragma_update(None, "synchronous", "NORMAL")?;
        let done = self.conn.unchecked_transaction().and_then(|tx| {
            let out = f(&tx)?;
            tx.commit()?;
            Ok(out)
        });
        self.conn.pragma_update(None, "synchronous", "FULL")?;
        Ok(done?)
    }

    pub fn journal_mode(&self) -> Result<String, StoreError> {
        Ok(self.conn.query_row("PRAGMA journal_mode", [], |r| r.get(0))?)
    }
}
