//! Model bundles: the signed envelopes, which version is current per tool type, which ran on a cell.

use std::collections::HashMap;
use std::sync::Arc;

use rusqlite::{params, OptionalExtension};
use swab_common::proto::{BundleListing, BundleRef};

use super::{insert_bundle, Store, StoreError};

/// A stored bundle envelope.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleRow {
    pub listing: BundleListing,
    pub envelope: Vec<u8>,
}

/// A bundle row from columns tool_type, version, payload_sha256, created_unix_s, expires_unix_s, envelope.
fn bundle_row(r: &rusqlite::Row<'_>, current: bool) -> rusqlite::Result<BundleRow> {
    Ok(BundleRow {
        listing: BundleListing {
            tool_type: r.get(0)?,
            version: r.get(1)?,
            payload_sha256: r.get(2)?,
            created_unix_s: r.get(3)?,
            expires_unix_s: r.get(4)?,
            current,
        },
        envelope: r.get(5)?,
    })
}

/// A stored envelope as served: which bundle it is, and its bytes.
#[derive(Debug, Clone)]
pub struct ServedEnvelope {
    pub bundle: BundleRef,
    pub envelope: Arc<[u8]>,
}

/// Envelopes by tool type and version, read from the store once each.
pub(crate) type EnvelopeCache = HashMap<(String, u64), ServedEnvelope>;

/// Envelopes kept in memory at most (a rollout serves one or two; older ones are read again if asked).
const ENVELOPES_CACHED: usize = 8;

impl Store {
    /// The envelope of `tool_type` v`version` with its payload digest, read once and then kept in memory
    /// (bundle rows are never changed once stored).
    pub fn served_envelope(
        &mut self,
        tool_type: &str,
        version: u64,
    ) -> Result<Option<ServedEnvelope>, StoreError> {
        let key = (tool_type.to_string(), version);
        if let Some(e) = self.envelopes.get(&key) {
            return Ok(Some(e.clone()));
        }
        let row: Option<(String, Vec<u8>)> = self
            .conn
            .query_row(
                "SELECT payload_sha256, envelope FROM bundles WHERE tool_type = ?1 AND version = ?2",
                params![tool_type, version],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()?;
        let Some((payload_sha256, envelope)) = row else { return Ok(None) };
        let served = ServedEnvelope {
            bundle: BundleRef { tool_type: tool_type.to_string(), version, payload_sha256 },
            envelope: envelope.into(),
        };
        if self.envelopes.len() >= ENVELOPES_CACHED {
            self.envelopes.clear();
        }
        self.envelopes.insert(key, served.clone());
        Ok(Some(served))
    }

    pub fn add_bundle(&self, listing: &BundleListing, envelope: &[u8]) -> Result<(), StoreError> {
        if !insert_bundle(&self.conn, listing, envelope)? {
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
        let rows = st.query_map([], |r| bundle_row(r, r.get::<_, i64>(6)? > 0))?;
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

    /// The tool type's current bundle: one row read, however many versions are stored (every bundle query
    /// and every learning ingest asks).
    pub fn current_bundle(&self, tool_type: &str) -> Result<Option<BundleRow>, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT b.tool_type, b.version, b.payload_sha256, b.created_unix_s, b.expires_unix_s, b.envelope
                 FROM bundle_current c JOIN bundles b ON b.tool_type = c.tool_type AND b.version = c.version
                 WHERE c.tool_type = ?1",
                [tool_type],
                |r| bundle_row(r, true),
            )
            .optional()?)
    }

    /// The tool type's current bundle version, without its envelope.
    pub fn current_version(&self, tool_type: &str) -> Result<Option<u64>, StoreError> {
        Ok(self
            .conn
            .prepare_cached("SELECT version FROM bundle_current WHERE tool_type = ?1")?
            .query_row([tool_type], |r| r.get(0))
            .optional()?)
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
