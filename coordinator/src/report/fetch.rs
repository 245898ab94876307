//! `swabctl report --round R --out DIR`: the round's data from the coordinator, the recordings of its
//! results from their agents (into `DIR/recordings/`, reusing files already there whose sha256 matches),
//! then the HTML report. A recording that cannot be fetched is named and the report says so for its task.

use std::path::{Path, PathBuf};

use swab_common::proto::RoundData;

use super::{write_report, ReportError, ReportFiles};
use crate::client::{ApiClient, FetchError, RecordingFetcher};

/// What [`fetch_round_report`] did.
#[derive(Debug)]
pub struct FetchedReport {
    pub files: ReportFiles,
    pub recordings_dir: PathBuf,
    /// Recordings downloaded now.
    pub fetched: Vec<String>,
    /// Recordings already in the directory with the agent's digest.
    pub reused: Vec<String>,
    /// Tasks with a result whose recording could not be had, and why.
    pub failed: Vec<(String, FetchError)>,
}

/// Where the report is: called once per task with a result, then once more when the HTML is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FetchProgress<'a> {
    /// `n` tasks with a result will have their recording fetched.
    Start {
        tasks: usize,
    },
    /// Bytes of one task's recording.
    Bytes {
        task_id: &'a str,
        done: u64,
        total: u64,
    },
    /// One task's recording is done (fetched, reused or failed).
    TaskDone {
        task_id: &'a str,
    },
    Writing,
}

/// Fetches round `round_id`'s data and recordings and writes `<out_dir>/round-<round_id>.html`.
pub async fn fetch_round_report(
    api: &ApiClient,
    fetcher: &RecordingFetcher,
    round_id: &str,
    out_dir: &Path,
    progress: &mut (dyn FnMut(FetchProgress<'_>) + Send),
) -> Result<FetchedReport, ReportError> {
    swab_common::proto::validate_id("round_id", round_id)
        .map_err(|e| ReportError::InvalidRound { round_id: round_id.to_string(), why: e.to_string() })?;
    let data: RoundData = api.round_data(round_id).await?;
    if data.round_id != round_id {
        return Err(ReportError::WrongRound { asked: round_id.to_string(), sent: data.round_id });
    }
    let recordings_dir = out_dir.join("recordings");
    std::fs::create_dir_all(&recordings_dir)
        .map_err(|source| ReportError::Io { path: recordings_dir.display().to_string(), source })?;
    let with_result: Vec<(String, String, String)> = data
        .tasks
        .iter()
        .filter_map(|t| {
            super::current_result(&data.results, &t.task_id)
                .map(|r| (t.task_id.clone(), r.report.plant.clone(), r.report.cell.clone()))
        })
        .collect();
    progress(FetchProgress::Start { tasks: with_result.len() });
    let (mut fetched, mut reused, mut failed) = (Vec::new(), Vec::new(), Vec::new());
    for (task_id, plant, cell) in with_result {
        // Task ids are checked by the recording path: no separators, no `..`.
        let path = match swab_host::recording::recording_path(&recordings_dir, &task_id) {
            Ok(p) => p,
            Err(e) => {
                failed.push((task_id.clone(), FetchError::BadTask(e.to_string())));
                progress(FetchProgress::TaskDone { task_id: &task_id });
                continue;
            }
        };
        let outcome = async {
            let info = fetcher.info(&plant, &cell, &task_id).await?;
            if swab_host::hash::sha256_file(&path).ok().as_deref() == Some(info.sha256.as_str()) {
                return Ok(false);
            }
            let mut on_bytes =
                |done, total| progress(FetchProgress::Bytes { task_id: &task_id, done, total });
            fetcher.download(&info, &path, &mut on_bytes).await.map(|_| true)
        }
        .await;
        match outcome {
            Ok(true) => fetched.push(task_id.clone()),
            Ok(false) => reused.push(task_id.clone()),
            Err(e) => {
                tracing::warn!("report {round_id}: recording of {task_id}: {e}");
                failed.push((task_id.clone(), e));
            }
        }
        progress(FetchProgress::TaskDone { task_id: &task_id });
    }
    progress(FetchProgress::Writing);
    let files = write_report(&data, &recordings_dir, out_dir)?;
    Ok(FetchedReport { files, recordings_dir, fetched, reused, failed })
}
