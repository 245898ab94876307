//! What the dashboard lists beyond the API's views: the plants, and a round's tasks one by one with the
//! cell of their latest attempt.

use super::{Store, StoreError};

/// One task of a round as the dashboard lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct RoundTask {
    pub task_id: String,
    pub plant: String,
    pub site_id: String,
    /// `pending`, `assigned`, `done`, `incomplete`, `unassignable` or `cancelled`.
    pub state: String,
    pub attempts: u32,
    /// The cell of the latest attempt, when one was made.
    pub cell: Option<String>,
}

/// A round lists at most this many tasks (the dispatch limit is 500 by default).
const MAX_ROUND_TASKS_LISTED: i64 = 100_000;

impl Store {
    /// Every plant the store knows (those with sites or cells), by name.
    pub fn plants(&self) -> Result<Vec<String>, StoreError> {
        let mut st = self.conn.prepare("SELECT id FROM plants ORDER BY id")?;
        let rows = st.query_map([], |r| r.get(0))?.collect::<Result<_, _>>()?;
        Ok(rows)
    }

    /// The tasks of `round_id` by plant and site, each with the cell of its latest attempt.
    pub fn round_tasks(&self, round_id: &str) -> Result<Vec<RoundTask>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT t.id, t.plant, t.site_id, t.state, t.attempts,
                    (SELECT a.cell FROM attempts a WHERE a.task_id = t.id ORDER BY a.attempt DESC LIMIT 1)
             FROM tasks t WHERE t.round_id = ?1 ORDER BY t.plant, t.site_id LIMIT ?2",
        )?;
        let rows = st
            .query_map(rusqlite::params![round_id, MAX_ROUND_TASKS_LISTED], |r| {
                Ok(from_row!(r => RoundTask { task_id, plant, site_id, state, attempts, cell }))
            })?
            .collect::<Result<_, _>>()?;
        Ok(rows)
    }
}
