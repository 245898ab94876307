//! Round reports: one self-contained HTML file per round (inline SVG plots, no external assets):
//! a results table, the faults and incomplete swabs, and per site a coverage heat map, force tracking
//! against the reference and the centroid error over time.
//!
//! Inputs: a round's [`RoundData`] (tasks, sites, results: from the [`Store`] with [`round_data`], or
//! over Zenoh from [`serve`]) and a directory of recordings fetched from the agents, one `<task_id>.mcap`
//! per task (`swab_host::recording::recording_path`). A missing or unreadable recording is reported for its
//! task; it never fails the report. [`fetch_round_report`] is `swabctl report`: round data from the
//! coordinator, recordings from the agents, then the HTML.

mod fetch;
mod plots;
mod serve;

pub use fetch::{fetch_round_report, FetchProgress, FetchedReport};
pub use serve::{answer, serve};

use crate::samples::{failed_reasons, local_time, QualityCriteria};
use crate::store::{SampleFilter, Store, StoreError};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use swab_common::proto::{Outcome, RoundData, RoundTask, SampleRecord, Site, StoredResult, TaskLocation};
use swab_common::trace::Phase;
use swab_host::recording::{Recording, SwabSeries};

/// Report errors.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("store: {0}")]
    Store(#[from] StoreError),
    #[error("round {0} is not in the store")]
    UnknownRound(String),
    #[error("task {0} is not in the store")]
    UnknownTask(String),
    #[error("invalid task id {task_id:?}: {why}")]
    InvalidTask { task_id: String, why: String },
    #[error("coordinator: {0}")]
    Api(#[from] crate::client::ClientError),
    #[error("zenoh: {what}: {source}")]
    Zenoh {
        what: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("report query refused: {0}")]
    BadQuery(#[source] swab_common::proto::ProtoError),
    #[error("asked the coordinator for round {asked}, it sent round {sent}")]
    WrongRound { asked: String, sent: String },
    #[error("invalid round id {round_id:?}: {why}")]
    InvalidRound { round_id: String, why: String },
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error(transparent)]
    Chart(#[from] swab_host::charts::ChartError),
}

/// What [`write_round_report`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportFiles {
    /// `<out_dir>/round-<round_id>.html`.
    pub html: PathBuf,
    pub tasks: usize,
    /// Tasks whose recording was absent from the recordings directory.
    pub missing_recordings: Vec<String>,
    /// Tasks whose recording was present but cut short or unreadable.
    pub damaged_recordings: Vec<String>,
}

/// One task of the round, with what is known about it.
struct TaskView {
    task_id: String,
    plant: String,
    site: Option<Site>,
    site_id: String,
    result: Option<StoredResult>,
    /// The current result's sample record (verdict, lab results), when the round data carries it.
    sample: Option<SampleRecord>,
    recording: RecordingState,
}

enum RecordingState {
    Missing,
    Unreadable(String),
    Read { series: Box<SwabSeries>, truncated: bool, attempt: Option<u32>, dropped: Option<u64> },
}

/// The tasks of a round. `Store::create_round` numbers them densely `<round>-0000`, `<round>-0001`, ...;
/// the store has no per-round task listing, so they are walked in that order until the first gap.
fn round_tasks(store: &Store, round_id: &str) -> Result<Vec<(String, String, String)>, ReportError> {
    let mut tasks = Vec::new();
    for n in 0.. {
        let id = format!("{round_id}-{n:04}");
        match store.task_target(&id) {
            Ok((plant, site, _tool)) => tasks.push((id, plant, site)),
            Err(StoreError::NotFound(_)) => break,
            Err(e) => return Err(e.into()),
        }
    }
    Ok(tasks)
}

fn read_recording(dir: &Path, task_id: &str) -> RecordingState {
    let path = dir.join(format!("{task_id}.mcap"));
    if !path.exists() {
        return RecordingState::Missing;
    }
    match Recording::open(&path).and_then(|r| Ok((r.series()?, r))) {
        Ok((series, r)) => RecordingState::Read {
            series: Box::new(series),
            truncated: r.truncated,
            attempt: r.meta.as_ref().map(|m| m.attempt),
            dropped: r.dropped(),
        },
        Err(e) => RecordingState::Unreadable(e.to_string()),
    }
}

/// The result that counts for `task_id` among `results`: the latest attempt not superseded, else the latest.
pub fn current_result<'a>(results: &'a [StoredResult], task_id: &str) -> Option<&'a StoredResult> {
    let mine = results.iter().filter(|r| r.report.task_id == task_id);
    mine.clone()
        .filter(|r| !r.superseded)
        .max_by_key(|r| r.report.attempt)
        .or_else(|| mine.max_by_key(|r| r.report.attempt))
}

/// A round's tasks (with their sites) and results, from the store.
pub fn round_data(store: &Store, round_id: &str) -> Result<RoundData, ReportError> {
    swab_common::proto::validate_id("round_id", round_id)
        .map_err(|e| ReportError::InvalidRound { round_id: round_id.to_string(), why: e.to_string() })?;
    let ids = round_tasks(store, round_id)?;
    if ids.is_empty() {
        return Err(ReportError::UnknownRound(round_id.to_string()));
    }
    let mut sites: BTreeMap<String, Vec<Site>> = BTreeMap::new();
    let mut tasks = Vec::with_capacity(ids.len());
    for (task_id, plant, site_id) in ids {
        if !sites.contains_key(&plant) {
            sites.insert(plant.clone(), store.sites(&plant, None)?);
        }
        let site = sites[&plant].iter().find(|s| s.id == site_id).cloned();
        tasks.push(RoundTask { task_id, plant, site_id, site });
    }
    // The report's store connection has no coordinator config: its verdicts use the default criteria.
    let samples = store.sample_records(SampleFilter::Round(round_id), &QualityCriteria::default())?;
    Ok(RoundData { round_id: round_id.to_string(), tasks, results: store.results(Some(round_id))?, samples })
}

/// Where a task ran: its round, plant, site and results, from the store.
pub fn task_location(store: &Store, task_id: &str) -> Result<TaskLocation, ReportError> {
    swab_common::proto::validate_id("task_id", task_id)
        .map_err(|e| ReportError::InvalidTask { task_id: task_id.to_string(), why: e.to_string() })?;
    let (plant, site_id, _tool) = match store.task_target(task_id) {
        Ok(t) => t,
        Err(StoreError::NotFound(_)) => return Err(ReportError::UnknownTask(task_id.to_string())),
        Err(e) => return Err(e.into()),
    };
    let site = store.sites(&plant, None)?.into_iter().find(|s| s.id == site_id);
    // Tasks are `<round>-NNNN` (see `round_tasks`); the store lists results per round, so the round's
    // results are filtered, falling back to all results for a task named otherwise.
    let prefix = task_id.rsplit_once('-').map(|(r, _)| r).filter(|r| !r.is_empty());
    let mut results: Vec<StoredResult> = match prefix {
        Some(r) => store.results(Some(r))?,
        None => Vec::new(),
    };
    results.retain(|r| r.report.task_id == task_id);
    if results.is_empty() && prefix.is_none() {
        results = store.results(None)?.into_iter().filter(|r| r.report.task_id == task_id).collect();
    }
    let round_id =
        results.first().map(|r| r.report.round_id.clone()).or(prefix.map(str::to_string)).unwrap_or_default();
    Ok(TaskLocation {
        round_id,
        task: RoundTask { task_id: task_id.to_string(), plant, site_id, site },
        results,
    })
}

/// Writes `<out_dir>/round-<round_id>.html` (out_dir is created) from the store.
pub fn write_round_report(
    store: &Store,
    round_id: &str,
    recordings_dir: &Path,
    out_dir: &Path,
) -> Result<ReportFiles, ReportError> {
    write_report(&round_data(store, round_id)?, recordings_dir, out_dir)
}

/// Writes `<out_dir>/round-<round_id>.html` (out_dir is created) from a round's data.
pub fn write_report(
    data: &RoundData,
    recordings_dir: &Path,
    out_dir: &Path,
) -> Result<ReportFiles, ReportError> {
    let round_id = data.round_id.as_str();
    swab_common::proto::validate_id("round_id", round_id)
        .map_err(|e| ReportError::InvalidRound { round_id: round_id.to_string(), why: e.to_string() })?;
    if data.tasks.is_empty() {
        return Err(ReportError::UnknownRound(round_id.to_string()));
    }
    let mut views = Vec::with_capacity(data.tasks.len());
    for t in &data.tasks {
        // Task ids name files: refuse one that is not a plain identifier (a hostile or broken reply).
        swab_common::proto::validate_id("task_id", &t.task_id)
            .map_err(|e| ReportError::InvalidTask { task_id: t.task_id.clone(), why: e.to_string() })?;
        let result = current_result(&data.results, &t.task_id).cloned();
        let sample = result
            .as_ref()
            .and_then(|r| data.samples.iter().find(|s| s.custody.sample_id == r.report.sample_id).cloned());
        views.push(TaskView {
            task_id: t.task_id.clone(),
            plant: t.plant.clone(),
            site: t.site.clone(),
            site_id: t.site_id.clone(),
            result,
            sample,
            recording: read_recording(recordings_dir, &t.task_id),
        });
    }
    let html = render(round_id, &views, now_ms())?;
    std::fs::create_dir_all(out_dir)
        .map_err(|source| ReportError::Io { path: out_dir.display().to_string(), source })?;
    let path = out_dir.join(format!("round-{round_id}.html"));
    std::fs::write(&path, html)
        .map_err(|source| ReportError::Io { path: path.display().to_string(), source })?;
    Ok(ReportFiles {
        html: path,
        tasks: views.len(),
        missing_recordings: views
            .iter()
            .filter(|v| matches!(v.recording, RecordingState::Missing))
            .map(|v| v.task_id.clone())
            .collect(),
        damaged_recordings: views
            .iter()
            .filter(|v| {
                matches!(v.recording, RecordingState::Unreadable(_))
                    || matches!(v.recording, RecordingState::Read { truncated: true, .. })
            })
            .map(|v| v.task_id.clone())
            .collect(),
    })
}

/// HTML text escaping.
fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

fn status(v: &TaskView) -> (&'static str, String) {
    match &v.result {
        None => ("pending", "no result yet".to_string()),
        Some(r) => match &r.report.outcome {
            Outcome::Complete => ("done", "complete".to_string()),
            Outcome::Incomplete { reason } => ("incomplete", format!("incomplete: {reason}")),
            // Never stored (the task is offered again), but named if one ever reaches a report.
            Outcome::HandedBack { reason } => ("pending", format!("handed back: {reason}")),
        },
    }
}

fn recording_note(v: &TaskView) -> String {
    match &v.recording {
        RecordingState::Missing => format!("No recording for task {} was provided.", v.task_id),
        RecordingState::Unreadable(e) => {
            format!("The recording of task {} could not be read: {e}", v.task_id)
        }
        RecordingState::Read { truncated, attempt, dropped, .. } => {
            let mut s = String::new();
            if *truncated {
                s.push_str(
                    "The recording is truncated (the agent stopped mid-swab); plots show what was saved. ",
                );
            }
            if let (Some(a), Some(r)) = (attempt, &v.result) {
                if *a != r.report.attempt {
                    let _ = write!(
                        s,
                        "The recording is of attempt {a}, the result of attempt {}. ",
                        r.report.attempt
                    );
                }
            }
            if let Some(d) = dropped.filter(|d| *d > 0) {
                let _ = write!(s, "{d} telemetry samples were dropped by the agent. ");
            }
            s
        }
    }
}

const STYLE: &str = "body{font-family:sans-serif;margin:2em;color:#222}table{border-collapse:collapse}\
td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}td.l,th.l{text-align:left}\
tr.incomplete{background:#fde2e2}tr.pending{background:#fff6d5}.note{color:#8a4b00}\
section.site{border-top:2px solid #ddd;margin-top:2em}.plots{display:flex;flex-wrap:wrap;gap:1em}";

fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// The quality verdict and the lab result in force of a task, as the results table shows them.
fn verdict_cells(v: &TaskView) -> (String, String) {
    match &v.sample {
        None => ("–".into(), "–".into()),
        Some(s) => {
            let q = if s.quality.pass {
                "PASS".to_string()
            } else {
                format!("FAIL: {}", failed_reasons(&s.quality))
            };
            let lab = s
                .lab_result()
                .map(|l| {
                    format!(
                        "{} {} ({}, {})",
                        l.verdict.as_str(),
                        l.organism,
                        l.entered_by,
                        local_time(l.entered_at_ms)
                    )
                })
                .unwrap_or_else(|| "awaiting lab".into());
            (q, lab)
        }
    }
}

fn render(round_id: &str, views: &[TaskView], generated_ms: u64) -> Result<String, ReportError> {
    let mut h = String::new();
    let done = views.iter().filter(|v| status(v).0 == "done").count();
    let incomplete = views.iter().filter(|v| status(v).0 == "incomplete").count();
    let pending = views.len() - done - incomplete;
    let mut plants: Vec<&str> = views.iter().map(|v| v.plant.as_str()).collect();
    plants.dedup();
    let times: Vec<u64> =
        views.iter().filter_map(|v| v.result.as_ref().map(|r| r.report.finished_at_ms)).collect();
    let sampled = match (times.iter().min(), times.iter().max()) {
        (Some(a), Some(b)) => format!("from {} to {}", local_time(*a), local_time(*b)),
        _ => "not yet".into(),
    };
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>Round {r}</title>\
         <style>{STYLE}</style></head><body>\n<h1>Swab round {r}</h1>\n\
         <p id=\"summary\">{n} tasks: {done} complete, {incomplete} incomplete, {pending} without a result.</p>\n\
         <p id=\"when\">Plant(s): {plants}. Sampled {sampled}. Report generated {generated}.</p>\n",
        r = esc(round_id),
        n = views.len(),
        plants = esc(&plants.join(", ")),
        sampled = esc(&sampled),
        generated = esc(&local_time(generated_ms)),
    );
    // Results table.
    h.push_str(
        "<h2>Results</h2>\n<table id=\"results\"><tr><th class=\"l\">task</th><th class=\"l\">site</th><th>zone</th>\
         <th class=\"l\">location</th><th class=\"l\">cell</th><th>attempt</th><th class=\"l\">outcome</th>\
         <th>coverage %</th><th>force RMSE N</th><th>centroid error mm</th><th>FuzzyEn</th><th>duration s</th>\
         <th class=\"l\">sample</th><th>bundle</th><th class=\"l\">collected</th><th class=\"l\">swab quality</th>\
         <th class=\"l\">lab result</th></tr>\n",
    );
    for v in views {
        let (class, text) = status(v);
        let (zone, location) = v
            .site
            .as_ref()
            .map(|s| (s.zone.to_string(), s.location.clone()))
            .unwrap_or(("?".into(), "?".into()));
        let r = v.result.as_ref().map(|r| &r.report);
        let m = r.and_then(|r| r.metrics.as_ref());
        let num = |x: Option<f64>, d: usize| x.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "–".into());
        let _ = writeln!(
            h,
            "<tr class=\"{class}\"><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{zone}</td><td class=\"l\">{}</td>\
             <td class=\"l\">{}</td><td>{}</td><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>\
             <td>{}</td><td class=\"l\">{}</td><td>{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td>\
             <td class=\"l\">{}</td></tr>",
            esc(&v.task_id),
            esc(&v.site_id),
            esc(&location),
            esc(r.map(|r| r.cell.as_str()).unwrap_or("–")),
            r.map(|r| r.attempt.to_string()).unwrap_or_else(|| "–".into()),
            esc(&text),
            num(m.map(|m| m.coverage_pct), 1),
            num(m.map(|m| m.force_rmse_n), 3),
            num(m.map(|m| m.centroid_error_mm), 2),
            num(m.map(|m| m.fuzzy_en), 3),
            num(m.map(|m| m.duration_s), 1),
            esc(r.map(|r| r.sample_id.as_str()).unwrap_or("–")),
            r.and_then(|r| r.bundle_version).map(|b| b.to_string()).unwrap_or_else(|| "–".into()),
            esc(&r.map(|r| local_time(r.finished_at_ms)).unwrap_or_else(|| "–".into())),
            esc(&verdict_cells(v).0),
            esc(&verdict_cells(v).1),
        );
    }
    h.push_str("</table>\n");
    // Faults and incomplete swabs.
    h.push_str("<h2>Faults and incomplete swabs</h2>\n<ul id=\"faults\">\n");
    let mut any = false;
    for v in views {
        let (class, text) = status(v);
        if class != "done" {
            any = true;
            let _ = writeln!(h, "<li>{} at {}: {}</li>", esc(&v.task_id), esc(&v.site_id), esc(&text));
        }
        if let RecordingState::Read { series, .. } = &v.recording {
            for e in &series.safety {
                any = true;
                let _ = writeln!(
                    h,
                    "<li>{} at {}: fault {} (code {}) in {:?} at {:.3} s: {}</li>",
                    esc(&v.task_id),
                    esc(&v.site_id),
                    esc(&e.kind),
                    e.code,
                    e.phase,
                    e.t_s,
                    esc(&e.reason)
                );
            }
        }
    }
    if !any {
        h.push_str("<li>None: every swab completed without a fault.</li>\n");
    }
    h.push_str("</ul>\n");
    // Per-site sections.
    for v in views {
        let _ = writeln!(
            h,
            "<section class=\"site\" id=\"site-{}-{}\"><h2>Site {} ({}), task {}</h2>",
            esc(&v.plant),
            esc(&v.site_id),
            esc(&v.site_id),
            esc(v.site.as_ref().map(|s| s.location.as_str()).unwrap_or("unknown location")),
            esc(&v.task_id)
        );
        let note = recording_note(v);
        if !note.is_empty() {
            let _ = writeln!(h, "<p class=\"note\">{}</p>", esc(&note));
        }
        if let RecordingState::Read { series, .. } = &v.recording {
            h.push_str("<div class=\"plots\">\n");
            let dose = coverage_dose(series);
            h.push_str(&plots::heat_map(&format!("Coverage dose, {}", v.site_id), &dose)?);
            let max = dose.iter().flatten().copied().fold(0.0, f64::max);
            h.push_str(&plots::colour_scale(max, "N, summed over tracking frames"));
            let force: Vec<(f64, f64, f64)> =
                series.force.iter().map(|m| (m.t_s, m.measured_n, m.reference_n)).collect();
            h.push_str(&plots::force_tracking(
                &format!("Force, {}", v.site_id),
                &force,
                &track_spans(series),
            )?);
            let d: Vec<(f64, f64)> = series.centroid.iter().map(|m| (m.t_s, m.error_m * 1e3)).collect();
            h.push_str(&plots::centroid_error(&format!("Centroid error D, {}", v.site_id), &d)?);
            h.push_str("</div>\n");
        }
        h.push_str("</section>\n");
    }
    h.push_str(
        "<section id=\"signature\"><h2>Review</h2><p>Reviewed by (name, signature): ______________________ \
         Date and time: ____________________</p></section>\n</body></html>\n",
    );
    Ok(h)
}

/// Per pad cell, the sum over tracking frames of the calibrated load: where, and how hard, the sponge
/// passed (the pad lies under the whole 10x10 cm site).
pub(crate) fn coverage_dose(s: &SwabSeries) -> [[f64; 16]; 16] {
    let mut dose = [[0.0; 16]; 16];
    for f in s.pad_frames.iter().filter(|f| f.phase == Phase::Track) {
        for (r, row) in f.forces.iter().enumerate().take(16) {
            for (c, v) in row.iter().enumerate().take(16) {
                if v.is_finite() && *v > 0.0 {
                    dose[r][c] += *v as f64;
                }
            }
        }
    }
    dose
}

/// Start and end of the tracking phase, s (None when the swab never tracked).
fn track_spans(s: &SwabSeries) -> Option<(f64, f64)> {
    let t: Vec<f64> = s.phase.iter().filter(|p| p.phase == Phase::Track).map(|p| p.t_s).collect();
    Some((*t.first()?, *t.last()?))
}
