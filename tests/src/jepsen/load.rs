//! Builds a [`History`] from what a run left behind: the coordinator's SQLite store, opened read-only, and
//! each agent's logs (one file per process start, the `tracing` lines of its operator's log) and state
//! folder (its outbox). Also the runner's read-only looks at the store during a run ([`open_attempts`],
//! [`open_tasks`]).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use rusqlite::{Connection, OpenFlags};
use swab_agent::fleet::durable::DurableState;

use super::checker::{AgentEvent, AgentHistory, Forgeries, History, ResultRow, TaskRow};

/// Where one agent's files are.
#[derive(Debug, Clone)]
pub struct AgentFiles {
    pub plant: String,
    pub cell: String,
    pub state_dir: PathBuf,
    /// One log per process start, in start order.
    pub logs: Vec<PathBuf>,
}

fn read_only(db: &Path) -> Result<Connection, String> {
    Connection::open_with_flags(db, OpenFlags::SQLITE_OPEN_READ_ONLY)
        .map_err(|e| format!("open {} read-only: {e}", db.display()))
}

/// An attempt offered to a cell, not refused or closed, whose result is not stored.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenAttempt {
    pub key: String,
    pub task_id: String,
    pub attempt: u32,
    pub round_id: String,
    pub site_id: String,
}

/// The open attempts of `plant/cell`, oldest first (none when the store cannot be read).
pub fn open_attempts(db: &Path, plant: &str, cell: &str) -> Vec<OpenAttempt> {
    let Ok(c) = read_only(db) else { return Vec::new() };
    let sql = "SELECT a.idempotency_key, a.task_id, a.attempt, t.round_id, t.site_id FROM attempts a
               JOIN tasks t ON t.id = a.task_id WHERE a.plant = ?1 AND a.cell = ?2
               AND a.state IN ('offered', 'accepted', 'started')
               AND a.idempotency_key NOT IN (SELECT idempotency_key FROM results) ORDER BY a.created_ms";
    let Ok(mut st) = c.prepare(sql) else { return Vec::new() };
    let rows = st.query_map([plant, cell], |r| {
        Ok(OpenAttempt {
            key: r.get(0)?,
            task_id: r.get(1)?,
            attempt: r.get(2)?,
            round_id: r.get(3)?,
            site_id: r.get(4)?,
        })
    });
    rows.map(|rows| rows.filter_map(Result::ok).collect()).unwrap_or_default()
}

/// Tasks still pending or assigned (`usize::MAX` when the store cannot be read).
pub fn open_tasks(db: &Path) -> usize {
    let Ok(c) = read_only(db) else { return usize::MAX };
    c.query_row("SELECT count(*) FROM tasks WHERE state IN ('pending', 'assigned')", [], |r| {
        r.get::<_, i64>(0)
    })
    .map(|n| n as usize)
    .unwrap_or(usize::MAX)
}

/// Every row of `sql` on the store at `db`, mapped by `f`; the error names the store.
fn rows<T>(
    conn: &Connection,
    db: &Path,
    sql: &str,
    f: impl FnMut(&rusqlite::Row<'_>) -> rusqlite::Result<T>,
) -> Result<Vec<T>, String> {
    let q = |e: rusqlite::Error| format!("read {}: {e}", db.display());
    let mut st = conn.prepare(sql).map_err(q)?;
    let all = st.query_map([], f).map_err(q)?.collect::<Result<Vec<T>, _>>().map_err(q);
    all
}

/// Reads the store at `db` (read-only) and the agents' files. Fails naming the file it could not read.
pub fn history(db: &Path, agents: &[AgentFiles], forgeries: Forgeries) -> Result<History, String> {
    let conn = read_only(db)?;
    let mut h = History { forgeries, ..Default::default() };
    h.tasks = rows(&conn, db, "SELECT id, round_id, plant, site_id, state FROM tasks ORDER BY id", |r| {
        Ok(TaskRow {
            id: r.get(0)?,
            round_id: r.get(1)?,
            plant: r.get(2)?,
            site_id: r.get(3)?,
            state: r.get(4)?,
        })
    })?;
    let sql =
        "SELECT idempotency_key, task_id, attempt, round_id, plant, cell, sample_id, superseded, report \
               FROM results";
    h.results = rows(&conn, db, sql, |r| {
        Ok(ResultRow {
            idempotency_key: r.get(0)?,
            task_id: r.get(1)?,
            attempt: r.get(2)?,
            round_id: r.get(3)?,
            plant: r.get(4)?,
            cell: r.get(5)?,
            sample_id: r.get(6)?,
            superseded: r.get(7)?,
            outcome: outcome_of(&r.get::<_, String>(8)?),
        })
    })?;
    let sql = "SELECT idempotency_key, task_id, attempt, plant, cell, state FROM attempts";
    for (k, v, state) in rows(&conn, db, sql, |r| {
        Ok((r.get::<_, String>(0)?, (r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?), r.get::<_, String>(5)?))
    })? {
        h.attempt_states.insert(k.clone(), state);
        h.attempts.insert(k, v);
    }
    for (plant, cell, status) in rows(&conn, db, "SELECT plant, id, status FROM cells", |r| {
        Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?, r.get::<_, Option<String>>(2)?))
    })? {
        if let Some(s) = status {
            h.statuses.insert((plant.clone(), cell.clone()), s);
        }
        h.listed_cells.insert((plant, cell));
    }
    h.learning_seen =
        rows(&conn, db, "SELECT idempotency_key FROM learning_seen", |r| r.get(0))?.into_iter().collect();
    // A manager's retry names its tasks in the audit trail's detail (`tasks ["id", ...]`).
    let details: Vec<String> =
        rows(&conn, db, "SELECT detail FROM audit WHERE action = 'round retry'", |r| r.get(0))?;
    for t in &h.tasks {
        let n = details.iter().filter(|d| d.contains(&format!("{:?}", t.id))).count();
        if n > 0 {
            h.retries.insert(t.id.clone(), n);
        }
    }
    for a in agents {
        h.agents.push(agent(a)?);
    }
    Ok(h)
}

/// The outcome word of a stored report's JSON (`complete`, `incomplete`, `handed_back`).
fn outcome_of(report: &str) -> String {
    let v: serde_json::Value = serde_json::from_str(report).unwrap_or_default();
    // `Outcome` is tagged by `outcome`: flattened into the report or nested under its own `outcome`.
    let o = &v["outcome"];
    o.as_str().or_else(|| o["outcome"].as_str()).unwrap_or_default().to_string()
}

fn agent(a: &AgentFiles) -> Result<AgentHistory, String> {
    let mut runs = Vec::new();
    for log in &a.logs {
        let text = std::fs::read_to_string(log).map_err(|e| format!("read {}: {e}", log.display()))?;
        runs.push(text.lines().filter_map(event).collect());
    }
    let outbox: BTreeSet<String> = if a.state_dir.exists() {
        let s = DurableState::open(&a.state_dir, swab_agent::fleet::now_ms()).map_err(|e| {
            format!("open the state of {}/{} in {}: {e}", a.plant, a.cell, a.state_dir.display())
        })?;
        s.outbox().map(|r| r.idempotency_key.clone()).collect()
    } else {
        BTreeSet::new()
    };
    Ok(AgentHistory { plant: a.plant.clone(), cell: a.cell.clone(), runs, outbox })
}

/// The value of `name=` in a `tracing` text line (fields are `name=value`, separated by spaces).
fn field<'a>(line: &'a str, name: &str) -> Option<&'a str> {
    let pat = format!(" {name}=");
    let at = line.find(&pat)? + pat.len();
    line[at..].split_whitespace().next()
}

/// The event of one log line of the agent's operator's log, if it is one the checker reads.
pub fn event(line: &str) -> Option<AgentEvent> {
    let task = || field(line, "task").map(String::from);
    let attempt = || field(line, "attempt").and_then(|a| a.parse().ok());
    if line.contains("task started:") {
        return Some(AgentEvent::Started {
            task_id: task()?,
            attempt: attempt()?,
            round_id: field(line, "round")?.into(),
            site_id: field(line, "site")?.into(),
        });
    }
    if line.contains("task ended") {
        return Some(AgentEvent::Ended { task_id: task()?, attempt: attempt()? });
    }
    if line.contains("task handed back:") {
        return Some(AgentEvent::HandedBack { task_id: task()?, attempt: attempt()? });
    }
    if line.contains("fault latched:") {
        return Some(AgentEvent::Latched);
    }
    if line.contains("fault cleared by operator") {
        return Some(AgentEvent::Cleared);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_operators_log_lines_become_events() {
        let started = "2026-12-21T20:00:00.1Z  INFO swab_agent::oplog: task started: swabbing site s1 at 8.0 N \
                       plant=p cell=c1 task=r1-0000 attempt=2 round=r1 site=s1 target_force_n=8 bundle=v1 queued=0";
        assert_eq!(
            event(started),
            Some(AgentEvent::Started {
                task_id: "r1-0000".into(),
                attempt: 2,
                round_id: "r1".into(),
                site_id: "s1".into()
            })
        );
        let ended =
            "2026-12-21T20:00:01Z  INFO swab_agent::oplog: task ended complete in 0.2 s plant=p cell=c1 \
                     task=r1-0000 attempt=2 outcome=\"complete\"";
        assert_eq!(event(ended), Some(AgentEvent::Ended { task_id: "r1-0000".into(), attempt: 2 }));
        let handed =
            "WARN swab_agent::oplog: task handed back: not started: the cell's fault latched (force 31.2 N) \
                      plant=p cell=c1 task=r1-0001 attempt=0 outcome=\"handed_back\"";
        assert_eq!(event(handed), Some(AgentEvent::HandedBack { task_id: "r1-0001".into(), attempt: 0 }));
        let latched =
            "ERROR swab_agent::fleet::worker: fault latched: force 31.2 N plant=p cell=c1 task=t attempt=0";
        assert_eq!(event(latched), Some(AgentEvent::Latched));
        assert_eq!(event("INFO swab_agent::fleet: fleet link running plant=p cell=c1"), None);
    }

    #[test]
    fn outcomes_are_read_from_the_stored_report() {
        assert_eq!(outcome_of(r#"{"outcome":"complete"}"#), "complete");
        assert_eq!(outcome_of(r#"{"outcome":{"outcome":"handed_back","reason":"x"}}"#), "handed_back");
    }
}
