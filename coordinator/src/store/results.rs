//! Results: stored once per attempt (the ack follows the commit), read back per round, and the force
//! RMSEs the canary decisions compare.

use rusqlite::{params, OptionalExtension};
use swab_common::proto::{Outcome, ResultReport, StoredResult};

use super::{corrupt, encode, AttemptState, Store, StoreError, TaskState};

impl Store {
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
        let attempt_state: Option<AttemptState> = tx
            .query_row("SELECT state FROM attempts WHERE idempotency_key = ?1", [&r.idempotency_key], |x| {
                x.get(0)
            })
            .optional()?;
        let Some(attempt_state) = attempt_state else {
            return Err(StoreError::NotFound(format!("no attempt {} was dispatched", r.idempotency_key)));
        };
        if matches!(r.outcome, Outcome::HandedBack { .. }) {
            // Not a sample: the attempt ends unstarted and its task is offered again (to another cell).
            let n = tx.execute(
                "UPDATE attempts SET state = ?2 WHERE idempotency_key = ?1 AND state IN (?3, ?4)",
                params![
                    r.idempotency_key,
                    AttemptState::Superseded,
                    AttemptState::Offered,
                    AttemptState::Accepted
                ],
            )?;
            if n > 0 {
                super::tasks::reopen_task_of(&tx, &r.idempotency_key)?;
            }
            tx.commit()?;
            return Ok(n > 0);
        }
        let superseded = attempt_state == AttemptState::Superseded;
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
                serde_json::to_string(r).map_err(encode("the result report"))?,
                now_ms
            ],
        )?;
        tx.execute(
            "UPDATE attempts SET state = ?2 WHERE idempotency_key = ?1",
            params![r.idempotency_key, AttemptState::Finished],
        )?;
        if !superseded {
            let state = if complete { TaskState::Done } else { TaskState::Incomplete };
            tx.execute("UPDATE tasks SET state = ?2 WHERE id = ?1", params![r.task_id, state])?;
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
            // Redone on the previous bundle after the canary guard stopped it: its metrics are not the
            // canary's.
            if let Some(guard) = &report.canary_guard {
                bad.push(format!("canary guard: {guard}"));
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
}
