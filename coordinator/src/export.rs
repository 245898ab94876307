//! Exports of the sample records: CSV (RFC 4180, through the `csv` crate) with one row per task's result
//! in force, timestamps in RFC 3339 (UTC) and units in the header; the attempts it superseded are named
//! in its `superseded_attempts` column, not given rows of their own. A number not measured is an empty
//! field.

use std::collections::BTreeMap;

use swab_common::proto::{Outcome, SampleRecord};

use crate::samples::{failed_reasons, rfc3339};

/// The header, units in brackets.
pub const CSV_HEADER: [&str; 30] = [
    "sample_id",
    "round_id",
    "task_id",
    "attempt",
    "plant",
    "cell",
    "site_id",
    "zone",
    "location",
    "started_at [RFC 3339 UTC]",
    "collected_at [RFC 3339 UTC]",
    "received_at [RFC 3339 UTC]",
    "dispatched_by",
    "bundle_version",
    "tool_type",
    "target_force [N]",
    "outcome",
    "outcome_reason",
    "coverage [%]",
    "force_rmse [N]",
    "force_rmse [% of target]",
    "centroid_error [mm]",
    "fuzzy_entropy [-]",
    "duration [s]",
    "swab_quality",
    "swab_quality_reasons",
    "lab_result",
    "organism",
    "lab_entered_by / at [RFC 3339 UTC]",
    "superseded_attempts",
];

/// What went wrong writing an export.
#[derive(Debug, thiserror::Error)]
#[error("writing the CSV export: {0}")]
pub struct ExportError(#[from] csv::Error);

/// The records as CSV: one row per task, its result in force (the records of superseded attempts are
/// listed in that row's `superseded_attempts`, with their lab results if any), in task order.
pub fn samples_csv(records: &[SampleRecord]) -> Result<String, ExportError> {
    let mut superseded: BTreeMap<&str, Vec<String>> = BTreeMap::new();
    for r in records.iter().filter(|r| r.superseded) {
        let lab = r
            .lab_result()
            .map(|l| format!(", lab {} {}", l.verdict.as_str(), l.organism))
            .unwrap_or_default();
        superseded
            .entry(r.custody.task_id.as_str())
            .or_default()
            .push(format!("attempt {} ({}{lab})", r.custody.attempt, r.custody.sample_id));
    }
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(CSV_HEADER)?;
    for r in records.iter().filter(|r| !r.superseded) {
        let c = &r.custody;
        let num = |v: Option<f64>, decimals: usize| v.map(|x| format!("{x:.decimals$}")).unwrap_or_default();
        let m = r.metrics.as_ref();
        let (outcome, reason) = match &r.outcome {
            Outcome::Complete => ("complete", ""),
            Outcome::Incomplete { reason } => ("incomplete", reason.as_str()),
            Outcome::HandedBack { reason } => ("handed_back", reason.as_str()),
        };
        let lab = r.lab_result();
        let row: [String; 30] = [
            c.sample_id.clone(),
            c.round_id.clone(),
            c.task_id.clone(),
            c.attempt.to_string(),
            c.plant.clone(),
            c.cell.clone(),
            c.site_id.clone(),
            r.site.as_ref().map(|s| s.zone.to_string()).unwrap_or_default(),
            r.site.as_ref().map(|s| s.location.clone()).unwrap_or_default(),
            c.started_at_ms.map(rfc3339).unwrap_or_default(),
            rfc3339(c.collected_at_ms),
            rfc3339(c.received_at_ms),
            c.dispatched_by.clone().unwrap_or_default(),
            c.bundle_version.map(|v| v.to_string()).unwrap_or_default(),
            r.tool_type.clone(),
            num(Some(r.target_force_n), 2),
            outcome.into(),
            reason.into(),
            num(m.map(|m| m.coverage_pct), 2),
            num(m.map(|m| m.force_rmse_n), 4),
            num(m.map(|m| 100.0 * m.force_rmse_n / r.target_force_n), 2),
            num(m.map(|m| m.centroid_error_mm), 3),
            num(m.map(|m| m.fuzzy_en), 4),
            num(m.map(|m| m.duration_s), 2),
            if r.quality.pass { "pass" } else { "fail" }.into(),
            failed_reasons(&r.quality),
            lab.map(|l| l.verdict.as_str().to_string()).unwrap_or_default(),
            lab.map(|l| l.organism.clone()).unwrap_or_default(),
            lab.map(|l| format!("{} {}", l.entered_by, rfc3339(l.entered_at_ms))).unwrap_or_default(),
            superseded.get(c.task_id.as_str()).map(|v| v.join("; ")).unwrap_or_default(),
        ];
        w.write_record(&row)?;
    }
    let bytes = w.into_inner().map_err(|e| ExportError(e.into_error().into()))?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;
    use swab_common::proto::{Custody, LabResult, LabVerdict, ResultMetrics, Site};

    use crate::samples::QualityCriteria;

    fn record(attempt: u32, complete: bool, superseded: bool) -> SampleRecord {
        let outcome = if complete {
            Outcome::Complete
        } else {
            Outcome::Incomplete { reason: "force 22.0 N, \"over\" the 20 N limit".into() }
        };
        let metrics = complete.then_some(ResultMetrics {
            coverage_pct: 96.5,
            force_rmse_n: 0.4,
            centroid_error_mm: 6.25,
            fuzzy_en: 0.31,
            duration_s: 92.0,
        });
        SampleRecord {
            custody: Custody {
                sample_id: format!("p1-c1-r1-0000-{attempt}"),
                round_id: "r1".into(),
                task_id: "r1-0000".into(),
                attempt,
                plant: "p1".into(),
                cell: "c1".into(),
                site_id: "a".into(),
                bundle_version: Some(3),
                started_at_ms: Some(1_797_867_500_000),
                collected_at_ms: 1_797_867_605_123,
                received_at_ms: 1_797_867_606_000,
                dispatched_by: Some("alice".into()),
            },
            site: Some(Site { id: "a".into(), zone: 1, location: "line 1, slicer".into(), area_cm2: 100.0 }),
            tool_type: "sponge".into(),
            target_force_n: 8.0,
            quality: QualityCriteria::default().verdict(&outcome, metrics.as_ref(), 8.0),
            outcome,
            metrics,
            superseded,
            lab: Vec::new(),
        }
    }

    #[test]
    fn one_row_per_current_result_with_units_times_and_lab_results() {
        let mut current = record(1, true, false);
        current.lab.push(LabResult {
            verdict: LabVerdict::Positive,
            organism: "Listeria monocytogenes".into(),
            note: String::new(),
            entered_by: "carol".into(),
            entered_at_ms: 1_797_900_000_000,
        });
        let text = samples_csv(&[record(0, false, true), current]).unwrap();
        let mut rd = csv::Reader::from_reader(text.as_bytes());
        let header: Vec<String> = rd.headers().unwrap().iter().map(String::from).collect();
        assert_eq!(header, CSV_HEADER);
        let rows: Vec<csv::StringRecord> = rd.records().map(Result::unwrap).collect();
        assert_eq!(rows.len(), 1, "the superseded attempt has no row of its own");
        let col = |name: &str| &rows[0][CSV_HEADER.iter().position(|h| h.starts_with(name)).unwrap()];
        assert_eq!(col("sample_id"), "p1-c1-r1-0000-1");
        assert_eq!(col("collected_at"), "2026-12-21T15:40:05.123Z");
        assert_eq!(col("coverage"), "96.50");
        assert_eq!(col("force_rmse [% of target]"), "5.00");
        assert_eq!(col("swab_quality"), "pass");
        assert_eq!(col("lab_result"), "positive");
        assert_eq!(col("organism"), "Listeria monocytogenes");
        assert!(col("lab_entered_by").starts_with("carol 2026-12-22T"), "{}", col("lab_entered_by"));
        assert_eq!(col("superseded_attempts"), "attempt 0 (p1-c1-r1-0000-0)");
    }

    #[test]
    fn a_faulted_swab_has_its_reason_quoted_and_empty_fields_for_what_was_not_measured() {
        let text = samples_csv(&[record(0, false, false)]).unwrap();
        let mut rd = csv::Reader::from_reader(text.as_bytes());
        let row = rd.records().next().unwrap().unwrap();
        let col = |name: &str| row[CSV_HEADER.iter().position(|h| h.starts_with(name)).unwrap()].to_string();
        assert_eq!(col("outcome"), "incomplete");
        assert_eq!(col("outcome_reason"), "force 22.0 N, \"over\" the 20 N limit");
        assert_eq!(col("coverage"), "");
        assert_eq!(col("swab_quality"), "fail");
        assert!(
            col("swab_quality_reasons").starts_with("cut short: force 22.0 N"),
            "{}",
            col("swab_quality_reasons")
        );
    }
}
