//! Rounds, their tasks (one per site) and the tasks' attempts: creation, offers and their answers,
//! supersede on a lost cell, the manager's retry.

use rusqlite::{params, OptionalExtension, Transaction};
use swab_common::proto::{
    idempotency_key, Refusal, RoundCancellation, RoundView, Site, TaskAssignment, TaskIssue, PROTO_VERSION,
};

use super::{corrupt, encode, AttemptState, Store, StoreError, TaskState};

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
            offer_deadline_ms: None,
        }
    }
}

/// The task of attempt `key` goes back to pending if it was assigned (a refusal, a supersede).
pub(super) fn reopen_task_of(tx: &Transaction<'_>, key: &str) -> Result<(), StoreError> {
    tx.execute(
        "UPDATE tasks SET state = ?2 WHERE state = ?3
         AND id = (SELECT task_id FROM attempts WHERE idempotency_key = ?1)",
        params![key, TaskState::Pending, TaskState::Assigned],
    )?;
    Ok(())
}

impl Store {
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
        let plan = serde_json::to_string(plan).map_err(encode("the round's plan"))?;
        for (n, (plant, site)) in sites.iter().enumerate() {
            tx.execute(
                "INSERT INTO tasks(id, round_id, plant, site_id, tool_type, target_force_n, plan, min_bundle_version, state)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                params![
                    format!("{round_id}-{n:04}"),
                    round_id,
                    plant,
                    site.id,
                    tool_type,
                    target_force_n,
                    plan,
                    min_bundle_version,
                    TaskState::Pending
                ],
            )?;
        }
        tx.commit()?;
        Ok(sites.len())
    }

    pub fn pending_tasks(&self) -> Result<Vec<PendingTask>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT id, round_id, plant, site_id, tool_type, target_force_n, plan, min_bundle_version, attempts
             FROM tasks WHERE state = ?1 ORDER BY id",
        )?;
        let rows = st
            .query_map([TaskState::Pending], |r| {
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

    pub fn count_tasks(&self, state: TaskState) -> Result<usize, StoreError> {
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
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                task.idempotency_key,
                task.task_id,
                task.attempt,
                task.plant,
                task.cell,
                AttemptState::Offered,
                now_ms
            ],
        )?;
        tx.execute(
            "UPDATE tasks SET state = ?3, attempts = ?2 WHERE id = ?1",
            params![task.task_id, task.attempt + 1, TaskState::Assigned],
        )?;
        tx.commit()?;
        Ok(())
    }

    pub fn record_accepted(&self, key: &str) -> Result<(), StoreError> {
        self.conn.execute(
            "UPDATE attempts SET state = ?2 WHERE idempotency_key = ?1 AND state = ?3",
            params![key, AttemptState::Accepted, AttemptState::Offered],
        )?;
        Ok(())
    }

    /// A refusal: the attempt is closed and the task waits for another cell.
    pub fn record_refused(&mut self, key: &str, refusal: &Refusal) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        let reason = serde_json::to_string(refusal).map_err(encode("the refusal"))?;
        tx.execute(
            "UPDATE attempts SET state = ?3, refusal = ?2 WHERE idempotency_key = ?1 AND state = ?4",
            params![key, reason, AttemptState::Refused, AttemptState::Offered],
        )?;
        reopen_task_of(&tx, key)?;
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
            "UPDATE attempts SET state = ?4 WHERE idempotency_key = ?1 AND plant = ?2 AND cell = ?3
             AND state IN (?5, ?6)",
            params![
                idempotency_key(task_id, attempt),
                plant,
                cell,
                AttemptState::Started,
                AttemptState::Offered,
                AttemptState::Accepted
            ],
        )?;
        Ok(())
    }

    /// Open (offered or accepted, not started) attempts of a cell: candidates for re-dispatch.
    pub fn unstarted_attempts(&self, plant: &str, cell: &str) -> Result<Vec<(String, String)>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT idempotency_key, task_id FROM attempts WHERE plant = ?1 AND cell = ?2 AND state IN (?3, ?4)",
        )?;
        let rows = st
            .query_map(params![plant, cell, AttemptState::Offered, AttemptState::Accepted], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })?;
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

    /// The tool type of a task.
    pub fn task_tool_type(&self, task_id: &str) -> Result<Option<String>, StoreError> {
        Ok(self
            .conn
            .query_row("SELECT tool_type FROM tasks WHERE id = ?1", [task_id], |r| r.get(0))
            .optional()?)
    }

    /// Supersedes an unstarted attempt and puts its task back to `pending`.
    pub fn supersede(&mut self, key: &str) -> Result<bool, StoreError> {
        let tx = self.conn.transaction()?;
        let n = tx.execute(
            "UPDATE attempts SET state = ?2 WHERE idempotency_key = ?1 AND state IN (?3, ?4)",
            params![key, AttemptState::Superseded, AttemptState::Offered, AttemptState::Accepted],
        )?;
        if n > 0 {
            reopen_task_of(&tx, key)?;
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
            let mut st = tx.prepare("SELECT id FROM tasks WHERE round_id = ?1 AND state = ?2 ORDER BY id")?;
            ids.extend(
                st.query_map(params![round, TaskState::Incomplete], |r| r.get::<_, String>(0))?
                    .collect::<Result<Vec<_>, _>>()?,
            );
        }
        for id in task_ids {
            let state: Option<TaskState> =
                tx.query_row("SELECT state FROM tasks WHERE id = ?1", [id], |r| r.get(0)).optional()?;
            match state {
                None => return Err(StoreError::NotFound(format!("no task {id}"))),
                Some(TaskState::Incomplete) => {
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
            tx.execute(
                "UPDATE tasks SET state = ?2 WHERE id = ?1 AND state = ?3",
                params![id, TaskState::Pending, TaskState::Incomplete],
            )?;
        }
        tx.commit()?;
        Ok(ids)
    }

    /// Which of these keys (queued on a cell) were taken back: superseded (the cell left) or expired (the
    /// offer was never answered); their tasks went, or go, to another attempt.
    pub fn superseded_among(&self, keys: &[String]) -> Result<Vec<String>, StoreError> {
        let mut out = Vec::new();
        let mut st = self.conn.prepare("SELECT state FROM attempts WHERE idempotency_key = ?1")?;
        for k in keys {
            let state: Option<AttemptState> = st.query_row([k], |r| r.get(0)).optional()?;
            if matches!(
                state,
                Some(AttemptState::Superseded | AttemptState::Expired | AttemptState::Cancelled)
            ) {
                out.push(k.clone());
            }
        }
        Ok(out)
    }

    /// A pending task no live cell can take: `unassignable` with the reason, offered again only by
    /// [`Store::reopen_unassignable`]. Returns whether it was pending.
    pub fn mark_unassignable(&self, task_id: &str, reason: &str, now_ms: u64) -> Result<bool, StoreError> {
        let n = self.conn.execute(
            "UPDATE tasks SET state = ?2, reason = ?3, changed_ms = ?4 WHERE id = ?1 AND state = ?5",
            params![task_id, TaskState::Unassignable, reason, now_ms, TaskState::Pending],
        )?;
        Ok(n > 0)
    }

    /// The fleet changed: every unassignable task is pending again. Returns how many.
    pub fn reopen_unassignable(&self, now_ms: u64) -> Result<usize, StoreError> {
        Ok(self.conn.execute(
            "UPDATE tasks SET state = ?1, reason = NULL, changed_ms = ?3 WHERE state = ?2",
            params![TaskState::Pending, TaskState::Unassignable, now_ms],
        )?)
    }

    /// Up to `limit` unassignable tasks, oldest first, with their reasons.
    pub fn unassignable_tasks(&self, limit: usize) -> Result<Vec<TaskIssue>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT id, round_id, plant, site_id, COALESCE(reason, ''), COALESCE(changed_ms, 0) FROM tasks
             WHERE state = ?1 ORDER BY changed_ms, id LIMIT ?2",
        )?;
        let rows = st.query_map(params![TaskState::Unassignable, limit as i64], |r| {
            Ok(TaskIssue {
                task_id: r.get(0)?,
                round_id: r.get(1)?,
                plant: r.get(2)?,
                site_id: r.get(3)?,
                cell: None,
                reason: r.get(4)?,
                since_ms: r.get(5)?,
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Up to `limit` assigned tasks whose open attempt (offered, accepted or started) was offered before
    /// `before_ms`, oldest first.
    pub fn stuck_tasks(&self, before_ms: u64, limit: usize) -> Result<Vec<TaskIssue>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT t.id, t.round_id, t.plant, t.site_id, a.cell, a.state, a.created_ms FROM tasks t
             JOIN attempts a ON a.task_id = t.id
             WHERE t.state = ?1 AND a.state IN (?2, ?3, ?4) AND a.created_ms < ?5
             ORDER BY a.created_ms, t.id LIMIT ?6",
        )?;
        let rows = st.query_map(
            params![
                TaskState::Assigned,
                AttemptState::Offered,
                AttemptState::Accepted,
                AttemptState::Started,
                before_ms,
                limit as i64
            ],
            |r| {
                let state: AttemptState = r.get(5)?;
                Ok(TaskIssue {
                    task_id: r.get(0)?,
                    round_id: r.get(1)?,
                    plant: r.get(2)?,
                    site_id: r.get(3)?,
                    cell: Some(r.get(4)?),
                    reason: format!("attempt {state} on the cell and no result yet"),
                    since_ms: r.get(6)?,
                })
            },
        )?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Offers never answered since before `before_ms` are closed as `expired` and their tasks go back to
    /// pending. Returns the expired attempts' keys.
    pub fn expire_offers(&mut self, before_ms: u64) -> Result<Vec<String>, StoreError> {
        let tx = self.conn.transaction()?;
        let keys: Vec<String> = {
            let mut st =
                tx.prepare("SELECT idempotency_key FROM attempts WHERE state = ?1 AND created_ms < ?2")?;
            let rows = st.query_map(params![AttemptState::Offered, before_ms], |r| r.get(0))?;
            rows.collect::<Result<_, _>>()?
        };
        for key in &keys {
            tx.execute(
                "UPDATE attempts SET state = ?2 WHERE idempotency_key = ?1 AND state = ?3",
                params![key, AttemptState::Expired, AttemptState::Offered],
            )?;
            reopen_task_of(&tx, key)?;
        }
        tx.commit()?;
        Ok(keys)
    }

    /// Rounds, newest first, with their tasks per state (`Some(id)`: that round only, which must exist).
    pub fn round_views(&self, round_id: Option<&str>) -> Result<Vec<RoundView>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT id, created_ms, cancel_reason, cancelled_ms FROM rounds WHERE ?1 IS NULL OR id = ?1
             ORDER BY created_ms DESC, id DESC",
        )?;
        let rows = st
            .query_map([round_id], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, u64>(1)?,
                    r.get::<_, Option<String>>(2)?,
                    r.get::<_, Option<u64>>(3)?,
                ))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        if let (Some(id), true) = (round_id, rows.is_empty()) {
            return Err(StoreError::NotFound(format!("no round {id}")));
        }
        let mut counts =
            self.conn.prepare("SELECT state, COUNT(*) FROM tasks WHERE round_id = ?1 GROUP BY state")?;
        let mut out = Vec::with_capacity(rows.len());
        for (id, created_ms, reason, at) in rows {
            let states: std::collections::BTreeMap<String, usize> = counts
                .query_map([&id], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)? as usize)))?
                .collect::<Result<_, _>>()?;
            out.push(RoundView {
                round_id: id,
                created_ms,
                tasks: states.values().sum(),
                states,
                cancelled: reason.map(|reason| RoundCancellation { reason, at_ms: at.unwrap_or(0) }),
            });
        }
        Ok(out)
    }

    /// Cancels a round: its attempts offered or accepted (not started) end `cancelled`, so the cells drop
    /// them when they reconcile, and its tasks not started end `cancelled`; a task whose swab is running
    /// stays assigned and its result is stored when it comes. The reason is recorded. Returns the tasks
    /// cancelled.
    pub fn cancel_round(&mut self, round_id: &str, reason: &str, now_ms: u64) -> Result<usize, StoreError> {
        let tx = self.conn.transaction()?;
        let before: Option<Option<String>> = tx
            .query_row("SELECT cancel_reason FROM rounds WHERE id = ?1", [round_id], |r| r.get(0))
            .optional()?;
        match before {
            None => return Err(StoreError::NotFound(format!("no round {round_id}"))),
            Some(Some(why)) => {
                return Err(StoreError::Invalid(format!("round {round_id} is already cancelled ({why})")))
            }
            Some(None) => {}
        }
        tx.execute(
            "UPDATE attempts SET state = ?2 WHERE state IN (?3, ?4)
             AND task_id IN (SELECT id FROM tasks WHERE round_id = ?1)",
            params![round_id, AttemptState::Cancelled, AttemptState::Offered, AttemptState::Accepted],
        )?;
        let n = tx.execute(
            "UPDATE tasks SET state = ?2, reason = ?3, changed_ms = ?4
             WHERE round_id = ?1 AND state IN (?5, ?6, ?7)
             AND NOT EXISTS (SELECT 1 FROM attempts a WHERE a.task_id = tasks.id AND a.state = ?8)",
            params![
                round_id,
                TaskState::Cancelled,
                format!("round cancelled: {reason}"),
                now_ms,
                TaskState::Pending,
                TaskState::Unassignable,
                TaskState::Assigned,
                AttemptState::Started
            ],
        )?;
        tx.execute(
            "UPDATE rounds SET cancel_reason = ?2, cancelled_ms = ?3 WHERE id = ?1",
            params![round_id, reason, now_ms],
        )?;
        tx.commit()?;
        Ok(n)
    }

    /// How many attempts the store holds (all states): what a task nobody can take must not grow.
    pub fn count_attempts(&self) -> Result<usize, StoreError> {
        Ok(self.conn.query_row("SELECT COUNT(*) FROM attempts", [], |r| r.get::<_, i64>(0))? as usize)
    }
}
