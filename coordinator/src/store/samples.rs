//! Sample records: each result with its chain of custody and quality verdict, the lab results entered
//! later (every entry kept, the newest in force), and each site's history.

use rusqlite::{params, OptionalExtension};
use swab_common::proto::{
    Custody, LabResult, LabVerdict, ResultReport, SampleRecord, SiteHistory, SiteSample, SiteTrend,
};

use super::{corrupt, Store, StoreError};
use crate::samples::QualityCriteria;

/// Which results [`Store::sample_records`] reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleFilter<'a> {
    All,
    Round(&'a str),
    Sample(&'a str),
    Site { plant: &'a str, site_id: &'a str },
}

/// One result row joined with its task and round.
struct Joined {
    report: ResultReport,
    superseded: bool,
    received_at_ms: u64,
    tool_type: String,
    target_force_n: f64,
    dispatched_by: Option<String>,
}

impl Store {
    /// Records who dispatched a round (for the samples' chain of custody).
    pub fn set_round_dispatcher(&self, round_id: &str, operator: &str) -> Result<(), StoreError> {
        self.conn
            .execute("UPDATE rounds SET dispatched_by = ?2 WHERE id = ?1", params![round_id, operator])?;
        Ok(())
    }

    /// Enters a lab result for a stored sample; refused, naming it, for a sample the store does not hold.
    /// Returns the sample's record with the new entry.
    pub fn record_lab_result(
        &self,
        sample_id: &str,
        lab: &LabResult,
        criteria: &QualityCriteria,
    ) -> Result<SampleRecord, StoreError> {
        let known: Option<String> = self
            .conn
            .query_row("SELECT sample_id FROM results WHERE sample_id = ?1 LIMIT 1", [sample_id], |r| {
                r.get(0)
            })
            .optional()?;
        if known.is_none() {
            return Err(StoreError::NotFound(format!(
                "no stored sample {sample_id} (sample ids are listed by `swabctl results`)"
            )));
        }
        self.conn.execute(
            "INSERT INTO lab_results(sample_id, verdict, organism, note, entered_by, entered_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![
                sample_id,
                lab.verdict.as_str(),
                lab.organism,
                lab.note,
                lab.entered_by,
                lab.entered_at_ms
            ],
        )?;
        self.sample_record(sample_id, criteria)
    }

    /// One sample's record (the newest result bearing that sample id).
    pub fn sample_record(
        &self,
        sample_id: &str,
        criteria: &QualityCriteria,
    ) -> Result<SampleRecord, StoreError> {
        self.sample_records(SampleFilter::Sample(sample_id), criteria)?
            .pop()
            .ok_or_else(|| StoreError::NotFound(format!("no stored sample {sample_id}")))
    }

    /// The lab results of a sample, oldest first.
    pub fn lab_results(&self, sample_id: &str) -> Result<Vec<LabResult>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT verdict, organism, note, entered_by, entered_ms FROM lab_results WHERE sample_id = ?1 ORDER BY id",
        )?;
        let rows = st
            .query_map([sample_id], |r| {
                Ok((r.get::<_, String>(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get::<_, u64>(4)?))
            })?
            .collect::<Result<Vec<(String, String, String, String, u64)>, _>>()?;
        rows.into_iter()
            .map(|(verdict, organism, note, entered_by, entered_at_ms)| {
                let verdict = match verdict.as_str() {
                    "positive" => LabVerdict::Positive,
                    "negative" => LabVerdict::Negative,
                    other => {
                        return Err(StoreError::Invalid(format!(
                            "lab_results row of {sample_id} has verdict {other:?}, not positive or negative"
                        )))
                    }
                };
                Ok(LabResult { verdict, organism, note, entered_by, entered_at_ms })
            })
            .collect()
    }

    /// The records of the results `filter` selects, in task and attempt order. A result is superseded
    /// when flagged so at ingest or when a later attempt of its task has a result that is not.
    pub fn sample_records(
        &self,
        filter: SampleFilter<'_>,
        criteria: &QualityCriteria,
    ) -> Result<Vec<SampleRecord>, StoreError> {
        let (round, sample, plant, site): (Option<&str>, Option<&str>, Option<&str>, Option<&str>) =
            match filter {
                SampleFilter::All => (None, None, None, None),
                SampleFilter::Round(r) => (Some(r), None, None, None),
                SampleFilter::Sample(s) => (None, Some(s), None, None),
                SampleFilter::Site { plant, site_id } => (None, None, Some(plant), Some(site_id)),
            };
        let sql =
            "SELECT r.report, r.superseded OR EXISTS (SELECT 1 FROM results n WHERE n.task_id = r.task_id
                AND n.superseded = 0 AND n.attempt > r.attempt),
             r.received_ms, t.tool_type, t.target_force_n, ro.dispatched_by
             FROM results r JOIN tasks t ON t.id = r.task_id JOIN rounds ro ON ro.id = r.round_id
             WHERE (?1 IS NULL OR r.round_id = ?1) AND (?2 IS NULL OR r.sample_id = ?2)
               AND (?3 IS NULL OR r.plant = ?3) AND (?4 IS NULL OR r.site_id = ?4)
             ORDER BY r.task_id, r.attempt";
        let mut st = self.conn.prepare(sql)?;
        let rows = st
            .query_map(params![round, sample, plant, site], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, bool>(1)?,
                    r.get::<_, u64>(2)?,
                    r.get::<_, String>(3)?,
                    r.get::<_, f64>(4)?,
                    r.get::<_, Option<String>>(5)?,
                ))
            })?
            .collect::<Result<Vec<_>, _>>()?;
        let mut out = Vec::with_capacity(rows.len());
        for (json, superseded, received_at_ms, tool_type, target_force_n, dispatched_by) in rows {
            let report: ResultReport = serde_json::from_str(&json).map_err(corrupt("results"))?;
            let j = Joined { report, superseded, received_at_ms, tool_type, target_force_n, dispatched_by };
            out.push(self.record_of(j, criteria)?);
        }
        Ok(out)
    }

    fn record_of(&self, j: Joined, criteria: &QualityCriteria) -> Result<SampleRecord, StoreError> {
        let r = j.report;
        let site = match self.site(&r.plant, &r.site_id) {
            Ok(s) => Some(s),
            Err(StoreError::NotFound(_)) => None,
            Err(e) => return Err(e),
        };
        let quality = criteria.verdict(&r.outcome, r.metrics.as_ref(), j.target_force_n);
        Ok(SampleRecord {
            lab: self.lab_results(&r.sample_id)?,
            custody: Custody {
                sample_id: r.sample_id,
                round_id: r.round_id,
                task_id: r.task_id,
                attempt: r.attempt,
                plant: r.plant,
                cell: r.cell,
                site_id: r.site_id,
                bundle_version: r.bundle_version,
                started_at_ms: r.started_at_ms,
                collected_at_ms: r.finished_at_ms,
                received_at_ms: j.received_at_ms,
                dispatched_by: j.dispatched_by,
            },
            site,
            tool_type: j.tool_type,
            target_force_n: j.target_force_n,
            outcome: r.outcome,
            metrics: r.metrics,
            quality,
            superseded: j.superseded,
        })
    }

    /// The sites of `plant` (or every plant), of `zone` (or all), each with its `last` newest current
    /// samples and their trend.
    pub fn site_histories(
        &self,
        plant: Option<&str>,
        zone: Option<u8>,
        last: usize,
        criteria: &QualityCriteria,
    ) -> Result<Vec<SiteHistory>, StoreError> {
        let mut st = self.conn.prepare(
            "SELECT plant, id FROM sites WHERE (?1 IS NULL OR plant = ?1) AND (?2 IS NULL OR zone = ?2)
             ORDER BY plant, zone, id",
        )?;
        let keys = st
            .query_map(params![plant, zone], |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?)))?
            .collect::<Result<Vec<_>, _>>()?;
        let mut out = Vec::with_capacity(keys.len());
        for (plant, site_id) in keys {
            let site = self.site(&plant, &site_id)?;
            let mut records =
                self.sample_records(SampleFilter::Site { plant: &plant, site_id: &site_id }, criteria)?;
            records.retain(|r| !r.superseded);
            records.sort_by_key(|r| std::cmp::Reverse(r.custody.collected_at_ms));
            let samples: Vec<SiteSample> = records
                .into_iter()
                .take(last)
                .map(|r| {
                    let lab = r.lab_result().cloned();
                    SiteSample {
                        quality_pass: r.quality.pass,
                        coverage_pct: r.metrics.as_ref().map(|m| m.coverage_pct),
                        force_rmse_n: r.metrics.as_ref().map(|m| m.force_rmse_n),
                        lab: lab.as_ref().map(|l| l.verdict),
                        organism: lab.map(|l| l.organism),
                        sample_id: r.custody.sample_id,
                        round_id: r.custody.round_id,
                        collected_at_ms: r.custody.collected_at_ms,
                    }
                })
                .collect();
            out.push(SiteHistory { trend: SiteTrend::of(&samples), plant, site, samples });
        }
        Ok(out)
    }

    /// A task's plan as dispatched (JSON of [`swab_common::plan::ZigzagSpec`]).
    pub fn task_plan(&self, task_id: &str) -> Result<swab_common::plan::ZigzagSpec, StoreError> {
        let json: String = self
            .conn
            .query_row("SELECT plan FROM tasks WHERE id = ?1", [task_id], |r| r.get(0))
            .optional()?
            .ok_or_else(|| StoreError::NotFound(format!("no task {task_id}")))?;
        serde_json::from_str(&json).map_err(corrupt("tasks"))
    }
}
