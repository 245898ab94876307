//! Enrolled cells: the ed25519 public key each cell seals its messages with. A cell that is not enrolled is
//! never listed and nothing it sends is believed; enrolling is an administrator's act on the coordinator's
//! host (`swab-coordinator cells enroll`).

use ed25519_dalek::VerifyingKey;
use rusqlite::{params, OptionalExtension};
use swab_common::bundle::key_id;

use super::{Store, StoreError};

/// An enrolled cell as `swab-coordinator cells list` shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Enrolment {
    pub plant: String,
    pub cell: String,
    pub key: VerifyingKey,
    pub enrolled_ms: u64,
    /// Who enrolled it (free text: the administrator's name), and why.
    pub note: String,
}

impl Enrolment {
    pub fn key_id(&self) -> String {
        key_id(&self.key)
    }
}

fn parse_key(plant: &str, cell: &str, hex_key: &str) -> Result<VerifyingKey, StoreError> {
    let bytes: [u8; 32] = hex::decode(hex_key).ok().and_then(|b| b.try_into().ok()).ok_or_else(|| {
        StoreError::Invalid(format!("the enrolled key of {plant}/{cell} is not 32 hex bytes"))
    })?;
    VerifyingKey::from_bytes(&bytes)
        .map_err(|_| StoreError::Invalid(format!("the enrolled key of {plant}/{cell} is not an ed25519 key")))
}

impl Store {
    /// Enrolls `plant/cell` with `key` (replacing an earlier key: a re-keyed cell). Returns the key it
    /// replaced, if any.
    pub fn enroll_cell(
        &self,
        plant: &str,
        cell: &str,
        key: &VerifyingKey,
        note: &str,
        now_ms: u64,
    ) -> Result<Option<VerifyingKey>, StoreError> {
        swab_common::proto::validate_id("plant", plant).map_err(|e| StoreError::Invalid(e.to_string()))?;
        swab_common::proto::validate_id("cell", cell).map_err(|e| StoreError::Invalid(e.to_string()))?;
        let before = self.enrolled_key(plant, cell)?;
        self.conn.execute(
            "INSERT INTO enrolled_cells(plant, cell, public_key, enrolled_ms, note) VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT(plant, cell) DO UPDATE SET public_key = ?3, enrolled_ms = ?4, note = ?5",
            params![plant, cell, hex::encode(key.as_bytes()), now_ms, note],
        )?;
        Ok(before)
    }

    /// Removes a cell's enrolment: from now on nothing it sends is believed. `false` when it was not enrolled.
    pub fn revoke_cell(&self, plant: &str, cell: &str) -> Result<bool, StoreError> {
        let n =
            self.conn.execute("DELETE FROM enrolled_cells WHERE plant = ?1 AND cell = ?2", [plant, cell])?;
        if n > 0 {
            self.conn.execute("UPDATE cells SET live = 0 WHERE plant = ?1 AND id = ?2", [plant, cell])?;
        }
        Ok(n > 0)
    }

    /// The key `plant/cell` is enrolled with.
    pub fn enrolled_key(&self, plant: &str, cell: &str) -> Result<Option<VerifyingKey>, StoreError> {
        let hex_key: Option<String> = self
            .conn
            .query_row(
                "SELECT public_key FROM enrolled_cells WHERE plant = ?1 AND cell = ?2",
                [plant, cell],
                |r| r.get(0),
            )
            .optional()?;
        hex_key.map(|h| parse_key(plant, cell, &h)).transpose()
    }

    /// Every enrolled cell, by plant and cell.
    pub fn enrolments(&self) -> Result<Vec<Enrolment>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT plant, cell, public_key, enrolled_ms, note FROM enrolled_cells ORDER BY plant, cell",
        )?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, i64>(3)?,
                    r.get::<_, String>(4)?,
                ))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter()
            .map(|(plant, cell, k, ms, note)| {
                let key = parse_key(&plant, &cell, &k)?;
                Ok(Enrolment { plant, cell, key, enrolled_ms: ms as u64, note })
            })
            .collect()
    }

    /// The cell an attempt was offered to, `None` when no such attempt was dispatched.
    pub fn attempt_cell(&self, idempotency_key: &str) -> Result<Option<(String, String)>, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT plant, cell FROM attempts WHERE idempotency_key = ?1",
                [idempotency_key],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()?)
    }
}
