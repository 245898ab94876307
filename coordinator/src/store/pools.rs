//! Fleet learning's statistics pools in their compact form ([`swab_common::region_stats::compact`]).
//!
//! Each swab's sums are stored as they arrived (the sealed message's bytes, never re-encoded) in
//! `learning_swabs`; the merged pool is held in memory and added to in place. Every [`CHECKPOINT_EVERY`]
//! swabs the merged pool is written once to `learning_checkpoints` (the same compact form) and the swabs it
//! covers are deleted, so the store stays bounded and a restart replays at most that many swabs onto the
//! last checkpoint. A pool of an older store (JSON in `learning_pools`) is read once as the starting point.

use std::collections::HashMap;
use std::sync::Arc;

use rusqlite::{params, OptionalExtension};
use swab_common::models::CellModelSet;
use swab_common::region_stats::{CompactLearning, SwabLearning};

use super::{Pool, Store, StoreError};

/// Swabs merged between two checkpoints of a pool.
pub const CHECKPOINT_EVERY: u32 = 32;

/// A pool: tool type, lifting digest (hex), train or held out.
type PoolKey = (String, String, Pool);

/// A pool in memory.
#[derive(Debug)]
struct CachedPool {
    learning: SwabLearning,
    since_checkpoint: u32,
}

/// The tool type's current model set, parsed once per version (every ingest asks for it).
#[derive(Debug, Clone)]
pub struct CurrentSet {
    pub tool_type: String,
    pub version: u64,
    pub set: Arc<CellModelSet>,
    pub lifting_sha256: [u8; 32],
    pub lifting_hex: String,
}

/// What the learning tables keep in memory.
#[derive(Debug, Default)]
pub(crate) struct LearningCache {
    pools: HashMap<PoolKey, CachedPool>,
    sets: HashMap<String, CurrentSet>,
}

fn corrupt(what: &str, e: impl std::fmt::Display) -> StoreError {
    StoreError::Invalid(format!("stored learning {what} unreadable: {e}"))
}

impl Store {
    /// The cached current set of `tool_type` if it is still `version`.
    pub fn cached_set(&self, tool_type: &str, version: u64) -> Option<CurrentSet> {
        self.learning.sets.get(tool_type).filter(|c| c.version == version).cloned()
    }

    pub fn cache_set(&mut self, current: CurrentSet) {
        self.learning.sets.insert(current.tool_type.clone(), current);
    }

    /// Loads a pool into memory (checkpoint, else an older store's JSON pool, then the swabs after it).
    fn load_pool(&mut self, key: &PoolKey, set: &CellModelSet, digest: &[u8; 32]) -> Result<(), StoreError> {
        if self.learning.pools.contains_key(key) {
            return Ok(());
        }
        let (tool, lifting, pool) = (&key.0, &key.1, key.2);
        let checkpoint: Option<(Vec<u8>, i64)> = self
            .conn
            .query_row(
                "SELECT stats, through_id FROM learning_checkpoints WHERE tool_type = ?1 AND lifting_sha256 = ?2 AND pool = ?3",
                params![tool, lifting, pool],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()?;
        let decode = |bytes: &[u8], what: &str| -> Result<CompactLearning, StoreError> {
            let c = CompactLearning::decode(bytes).map_err(|e| corrupt(what, e))?;
            c.check(set, digest).map_err(|e| corrupt(what, e))?;
            Ok(c)
        };
        let (mut learning, through) = match checkpoint {
            Some((bytes, through)) => {
                let c = decode(&bytes, "checkpoint")?;
                (SwabLearning::from_compact(set, &c).map_err(|e| corrupt("checkpoint", e))?, through)
            }
            None => {
                let legacy: Option<String> = self
                    .conn
                    .query_row(
                        "SELECT stats FROM learning_pools WHERE tool_type = ?1 AND lifting_sha256 = ?2 AND pool = ?3",
                        params![tool, lifting, pool],
                        |r| r.get(0),
                    )
                    .optional()?;
                let learning = match legacy {
                    Some(text) => {
                        let l: SwabLearning =
                            serde_json::from_str(&text).map_err(|e| corrupt("pool (JSON)", e))?;
                        l.check(set).map_err(|e| corrupt("pool (JSON)", e))?;
                        l
                    }
                    None => SwabLearning::new(set),
                };
                (learning, 0)
            }
        };
        let mut since_checkpoint = 0;
        {
            let mut st = self.conn.prepare(
                "SELECT stats FROM learning_swabs WHERE tool_type = ?1 AND lifting_sha256 = ?2 AND pool = ?3 AND id > ?4 ORDER BY id",
            )?;
            let swabs = st.query_map(params![tool, lifting, pool, through], |r| r.get::<_, Vec<u8>>(0))?;
            for bytes in swabs {
                let c = decode(&bytes?, "swab")?;
                learning.merge_compact(set, &c).map_err(|e| corrupt("swab", e))?;
                since_checkpoint += 1;
            }
        }
        self.learning.pools.insert(key.clone(), CachedPool { learning, since_checkpoint });
        Ok(())
    }

    /// Merges one swab's checked compact statistics (`raw`: their bytes as received) into a pool, once per
    /// attempt: false when this attempt was seen before. Stores `raw` as it is; checkpoints every
    /// [`CHECKPOINT_EVERY`] swabs.
    #[allow(clippy::too_many_arguments)]
    pub fn merge_compact_learning(
        &mut self,
        idempotency_key: &str,
        current: &CurrentSet,
        pool: Pool,
        stats: &CompactLearning,
        raw: &[u8],
        now_ms: u64,
    ) -> Result<bool, StoreError> {
        let key: PoolKey = (current.tool_type.clone(), current.lifting_hex.clone(), pool);
        self.load_pool(&key, &current.set, &current.lifting_sha256)?;
        let result = self.merge_in_tx(&key, idempotency_key, current, stats, raw, now_ms);
        if result.is_err() {
            // The memory may be ahead of the store: read the pool again on next use.
            self.learning.pools.remove(&key);
        }
        result
    }

    fn merge_in_tx(
        &mut self,
        key: &PoolKey,
        idempotency_key: &str,
        current: &CurrentSet,
        stats: &CompactLearning,
        raw: &[u8],
        now_ms: u64,
    ) -> Result<bool, StoreError> {
        let tx = self.conn.transaction()?;
        let fresh = tx.execute(
            "INSERT OR IGNORE INTO learning_seen(idempotency_key, received_ms) VALUES (?1, ?2)",
            params![idempotency_key, now_ms],
        )? == 1;
        if !fresh {
            return Ok(false);
        }
        tx.execute(
            "INSERT INTO learning_swabs(tool_type, lifting_sha256, pool, stats) VALUES (?1, ?2, ?3, ?4)",
            params![key.0, key.1, key.2, raw],
        )?;
        let id = tx.last_insert_rowid();
        let cached =
            self.learning.pools.get_mut(key).ok_or_else(|| StoreError::Invalid("pool not loaded".into()))?;
        cached.learning.merge_compact(&current.set, stats).map_err(|e| StoreError::Invalid(e.to_string()))?;
        cached.since_checkpoint += 1;
        if cached.since_checkpoint >= CHECKPOINT_EVERY {
            let bytes = cached
                .learning
                .to_compact(&current.lifting_sha256)
                .map_err(|e| StoreError::Invalid(e.to_string()))?;
            tx.execute(
                "INSERT INTO learning_checkpoints(tool_type, lifting_sha256, pool, samples, through_id, stats)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6)
                 ON CONFLICT(tool_type, lifting_sha256, pool) DO UPDATE SET samples = ?4, through_id = ?5, stats = ?6",
                params![key.0, key.1, key.2, cached.learning.samples(), id, bytes],
            )?;
            tx.execute(
                "DELETE FROM learning_swabs WHERE tool_type = ?1 AND lifting_sha256 = ?2 AND pool = ?3 AND id <= ?4",
                params![key.0, key.1, key.2, id],
            )?;
            cached.since_checkpoint = 0;
        }
        tx.commit()?;
        Ok(true)
    }

    /// A pool's merged statistics (loaded on first use); `None` when it holds no transition.
    pub fn pool_learning(
        &mut self,
        current: &CurrentSet,
        pool: Pool,
    ) -> Result<Option<&SwabLearning>, StoreError> {
        let key: PoolKey = (current.tool_type.clone(), current.lifting_hex.clone(), pool);
        self.load_pool(&key, &current.set, &current.lifting_sha256)?;
        Ok(self.learning.pools.get(&key).map(|c| &c.learning).filter(|l| l.samples() > 0))
    }

    /// Transitions in a pool as last loaded or merged in memory (`None`: not loaded since the store opened).
    pub fn pool_samples(&self, tool_type: &str, lifting_hex: &str, pool: Pool) -> Option<u64> {
        self.learning
            .pools
            .get(&(tool_type.to_string(), lifting_hex.to_string(), pool))
            .map(|c| c.learning.samples())
    }
}
