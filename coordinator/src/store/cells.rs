//! Plants, cells (liveliness and last status) and sites.

use rusqlite::{params, OptionalExtension, Row};
use swab_common::proto::{AgentStatus, Site};

use super::{corrupt, encode, AttemptState, Store, StoreError};

/// A cell as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct CellRow {
    pub plant: String,
    pub cell: String,
    pub live: bool,
    pub status: Option<AgentStatus>,
    pub open_attempts: usize,
}

/// A `sites` row selected as `id, zone, location, area_cm2`.
fn site_row(r: &Row<'_>) -> rusqlite::Result<Site> {
    Ok(Site { id: r.get(0)?, zone: r.get(1)?, location: r.get(2)?, area_cm2: r.get(3)? })
}

impl Store {
    pub(super) fn ensure_plant(&self, plant: &str) -> Result<(), StoreError> {
        self.conn.execute("INSERT OR IGNORE INTO plants(id) VALUES (?1)", [plant])?;
        Ok(())
    }

    pub fn upsert_site(&self, plant: &str, site: &Site) -> Result<(), StoreError> {
        self.ensure_plant(plant)?;
        self.conn.execute(
            "INSERT INTO sites(plant, id, zone, location, area_cm2) VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT(plant, id) DO UPDATE SET zone = ?3, location = ?4, area_cm2 = ?5",
            params![plant, site.id, site.zone, site.location, site.area_cm2],
        )?;
        Ok(())
    }

    pub fn sites(&self, plant: &str, zone: Option<u8>) -> Result<Vec<Site>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT id, zone, location, area_cm2 FROM sites WHERE plant = ?1 AND (?2 IS NULL OR zone = ?2) ORDER BY id",
        )?;
        let rows = st.query_map(params![plant, zone], site_row)?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    pub(super) fn site(&self, plant: &str, id: &str) -> Result<Site, StoreError> {
        self.conn
            .query_row(
                "SELECT id, zone, location, area_cm2 FROM sites WHERE plant = ?1 AND id = ?2",
                [plant, id],
                site_row,
            )
            .optional()?
            .ok_or_else(|| StoreError::NotFound(format!("site {plant}/{id}")))
    }

    pub fn set_live(&self, plant: &str, cell: &str, live: bool) -> Result<(), StoreError> {
        self.ensure_plant(plant)?;
        self.conn.execute(
            "INSERT INTO cells(plant, id, live) VALUES (?1, ?2, ?3) ON CONFLICT(plant, id) DO UPDATE SET live = ?3",
            params![plant, cell, live],
        )?;
        Ok(())
    }

    /// Marks every cell not live (at start: liveliness is re-learned from the tokens present).
    pub fn reset_liveness(&self) -> Result<(), StoreError> {
        self.conn.execute("UPDATE cells SET live = 0", [])?;
        Ok(())
    }

    /// Stores a cell's last status in one transaction that is not synced to disk before it returns (WAL at
    /// `synchronous = NORMAL` for this transaction only). A status is the cell's own state, which it
    /// publishes again every second: a power cut costs at most the last ones, a kill of the process costs
    /// nothing (the WAL is written), and the next synchronous commit (a result, a merge) syncs it with its
    /// own. An fsync per status was the largest single cost of an idle fleet of 100 cells
    /// (docs/measurements.md).
    pub fn set_status(&self, status: &AgentStatus) -> Result<(), StoreError> {
        let json = serde_json::to_string(status).map_err(encode("cell status"))?;
        self.unsynced(|conn| {
            conn.prepare_cached("INSERT OR IGNORE INTO plants(id) VALUES (?1)")?.execute([&status.plant])?;
            conn.prepare_cached(
                "INSERT INTO cells(plant, id, live, status) VALUES (?1, ?2, 0, ?3) ON CONFLICT(plant, id) DO UPDATE SET status = ?3",
            )?
            .execute(params![status.plant, status.cell, json])?;
            if let Some(b) = &status.bundle {
                conn.prepare_cached("INSERT OR IGNORE INTO bundle_runs(tool_type, version) VALUES (?1, ?2)")?
                    .execute(params![b.tool_type, b.version])?;
            }
            Ok(())
        })
    }

    pub fn cells(&self) -> Result<Vec<CellRow>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT c.plant, c.id, c.live, c.status,
               (SELECT COUNT(*) FROM attempts a WHERE a.plant = c.plant AND a.cell = c.id
                AND a.state IN (?1, ?2, ?3))
             FROM cells c ORDER BY c.plant, c.id",
        )?;
        let rows = st
            .query_map(params![AttemptState::Offered, AttemptState::Accepted, AttemptState::Started], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, bool>(2)?,
                    r.get::<_, Option<String>>(3)?,
                    r.get::<_, i64>(4)?,
                ))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter()
            .map(|(plant, cell, live, status, open)| {
                Ok(CellRow {
                    plant,
                    cell,
                    live,
                    status: status.map(|s| serde_json::from_str(&s)).transpose().map_err(corrupt("cells"))?,
                    open_attempts: open as usize,
                })
            })
            .collect()
    }
}
