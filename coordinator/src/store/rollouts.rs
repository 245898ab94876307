//! Fleet learning's tables: the last refit per pool and the canary rollouts of refitted bundles (the
//! statistics pools: [`super::pools`]).

use rusqlite::{params, OptionalExtension};
use swab_common::proto::BundleListing;

use super::{insert_bundle, RolloutState, Store, StoreError};

/// A rollout row.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutRow {
    pub tool_type: String,
    pub version: u64,
    pub from_version: u64,
    pub plant: String,
    pub cell: String,
    pub state: RolloutState,
    pub baseline_rmse_n: Option<f64>,
    pub note: String,
}

impl Store {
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

    /// Stores a refitted bundle and starts its canary on one cell, in one transaction; `train_samples` is
    /// the training pool the refit used (see [`Store::rolled_back_pool`]).
    #[allow(clippy::too_many_arguments)]
    pub fn start_canary(
        &mut self,
        listing: &BundleListing,
        envelope: &[u8],
        from_version: u64,
        canary: (&str, &str),
        baseline_rmse_n: Option<f64>,
        train_samples: u64,
        now_ms: u64,
    ) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        if !insert_bundle(&tx, listing, envelope)? {
            return Err(StoreError::Invalid(format!(
                "bundle {} v{} already stored: a refit needs a new version",
                listing.tool_type, listing.version
            )));
        }
        tx.execute(
            "INSERT INTO rollouts(tool_type, version, from_version, plant, cell, state, baseline_rmse_n, started_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            params![
                listing.tool_type,
                listing.version,
                from_version,
                canary.0,
                canary.1,
                RolloutState::Canary,
                baseline_rmse_n,
                now_ms
            ],
        )?;
        tx.execute(
            "INSERT INTO rollout_pools(tool_type, version, train_samples) VALUES (?1, ?2, ?3)",
            params![listing.tool_type, listing.version, train_samples],
        )?;
        tx.commit()?;
        Ok(())
    }

    /// Ends a canary: promoted or rolled back, with the reason.
    pub fn decide_rollout(
        &self,
        tool_type: &str,
        version: u64,
        state: RolloutState,
        note: &str,
        now_ms: u64,
    ) -> Result<(), StoreError> {
        self.conn.execute(
            "UPDATE rollouts SET state = ?3, note = ?4, decided_ms = ?5 WHERE tool_type = ?1 AND version = ?2",
            params![tool_type, version, state, note, now_ms],
        )?;
        Ok(())
    }

    /// The training pool size of the newest rolled-back refit of a tool type, if any (a pool that produced
    /// a rolled-back set is not refitted again until it has grown materially).
    pub fn rolled_back_pool(&self, tool_type: &str) -> Result<Option<u64>, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT p.train_samples FROM rollouts r JOIN rollout_pools p
                   ON p.tool_type = r.tool_type AND p.version = r.version
                 WHERE r.tool_type = ?1 AND r.state = ?2 ORDER BY r.decided_ms DESC, r.version DESC LIMIT 1",
                params![tool_type, RolloutState::RolledBack],
                |r| r.get(0),
            )
            .optional()?)
    }

    /// The running canary of a tool type, if any (one row read: every bundle query and ingest asks).
    pub fn active_canary(&self, tool_type: &str) -> Result<Option<RolloutRow>, StoreError> {
        Ok(self
            .conn
            .prepare_cached(&format!(
                "{ROLLOUT_COLUMNS} WHERE tool_type = ?1 AND state = ?2 ORDER BY started_ms DESC, version DESC LIMIT 1"
            ))?
            .query_row(params![tool_type, RolloutState::Canary], rollout_row)
            .optional()?)
    }

    /// Every rollout, newest first.
    pub fn rollouts(&self) -> Result<Vec<RolloutRow>, StoreError> {
        let mut st =
            self.conn.prepare(&format!("{ROLLOUT_COLUMNS} ORDER BY started_ms DESC, version DESC"))?;
        let rows = st.query_map([], rollout_row)?;
        Ok(rows.collect::<Result<_, _>>()?)
    }
}

/// The columns [`rollout_row`] reads, in its order.
const ROLLOUT_COLUMNS: &str =
    "SELECT tool_type, version, from_version, plant, cell, state, baseline_rmse_n, note FROM rollouts";

fn rollout_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<RolloutRow> {
    Ok(from_row!(r => RolloutRow {
        tool_type, version, from_version, plant, cell, state, baseline_rmse_n, note
    }))
}
