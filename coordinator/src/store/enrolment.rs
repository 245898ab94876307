//! Enrolled cells and operators: the ed25519 public key each cell seals its messages with, and each
//! operator their commands. A cell that is not enrolled is never listed and nothing it sends is believed;
//! a state-changing command from anyone but an enrolled operator is refused. Enrolling is an
//! administrator's act on the coordinator's host (`swab-coordinator cells enroll`, `operators enroll`).
//! Every operator command is recorded in the audit trail with who and when.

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
        // Asked for every message a cell sends: the statement is prepared once.
        let hex_key: Option<String> = self
            .conn
            .prepare_cached("SELECT public_key FROM enrolled_cells WHERE plant = ?1 AND cell = ?2")?
            .query_row([plant, cell], |r| r.get(0))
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
            .prepare_cached("SELECT plant, cell FROM attempts WHERE idempotency_key = ?1")?
            .query_row([idempotency_key], |r| Ok((r.get(0)?, r.get(1)?)))
            .optional()?)
    }
}

/// An enrolled operator (a plant manager or engineer whose commands the coordinator obeys).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Operator {
    pub name: String,
    pub key: VerifyingKey,
    pub enrolled_ms: u64,
    pub note: String,
}

impl Store {
    /// Enrols operator `name` with `key` (replacing an earlier key). Returns the key it replaced, if any.
    pub fn enroll_operator(
        &self,
        name: &str,
        key: &VerifyingKey,
        note: &str,
        now_ms: u64,
    ) -> Result<Option<VerifyingKey>, StoreError> {
        swab_common::proto::validate_id("operator", name).map_err(|e| StoreError::Invalid(e.to_string()))?;
        let before = self.operators()?.into_iter().find(|o| o.name == name).map(|o| o.key);
        self.conn.execute(
            "INSERT INTO operators(name, public_key, enrolled_ms, note) VALUES (?1, ?2, ?3, ?4)
             ON CONFLICT(name) DO UPDATE SET public_key = ?2, enrolled_ms = ?3, note = ?4",
            params![name, hex::encode(key.as_bytes()), now_ms, note],
        )?;
        Ok(before)
    }

    /// Removes an operator: from now on their commands are refused. `false` when there was none.
    pub fn revoke_operator(&self, name: &str) -> Result<bool, StoreError> {
        Ok(self.conn.execute("DELETE FROM operators WHERE name = ?1", [name])? > 0)
    }

    /// The enrolled operator holding `key`, if any.
    pub fn operator_with_key(&self, key: &VerifyingKey) -> Result<Option<String>, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT name FROM operators WHERE public_key = ?1",
                [hex::encode(key.as_bytes())],
                |r| r.get(0),
            )
            .optional()?)
    }

    pub fn operators(&self) -> Result<Vec<Operator>, StoreError> {
        let mut st =
            self.conn.prepare("SELECT name, public_key, enrolled_ms, note FROM operators ORDER BY name")?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, i64>(2)?,
                    r.get::<_, String>(3)?,
                ))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter()
            .map(|(name, k, ms, note)| {
                let key = parse_key("operator", &name, &k)?;
                Ok(Operator { name, key, enrolled_ms: ms as u64, note })
            })
            .collect()
    }

    /// Records what an operator did (the audit trail).
    pub fn record_audit(
        &self,
        operator: &str,
        action: &str,
        detail: &str,
        now_ms: u64,
    ) -> Result<(), StoreError> {
        self.conn.execute(
            "INSERT INTO audit(at_ms, operator, action, detail) VALUES (?1, ?2, ?3, ?4)",
            params![now_ms, operator, action, detail],
        )?;
        Ok(())
    }

    /// The audit trail, newest first, at most `limit` entries: (at_ms, operator, action, detail).
    pub fn audit(&self, limit: usize) -> Result<Vec<(u64, String, String, String)>, StoreError> {
        let mut st = self
            .conn
            .prepare("SELECT at_ms, operator, action, detail FROM audit ORDER BY id DESC LIMIT ?1")?;
        let rows = st.query_map([limit as i64], |r| {
            Ok((r.get::<_, i64>(0)? as u64, r.get(1)?, r.get(2)?, r.get(3)?))
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }
}
