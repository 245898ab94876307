//! The swab recording format, shared by the agent (which writes recordings) and the coordinator (which
//! reads them into reports): topics, message types and schemas ([`messages`]), the task metadata
//! ([`RecordingMeta`]), the file naming ([`recording_path`]) and the reader ([`reader`]).

pub mod messages;
pub mod reader;

pub use messages::TOPICS;
pub use reader::{ChannelInfo, PadFrame, RawMessage, Recording, SwabSeries};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Errors of recording and reading recordings.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: MCAP: {source}")]
    Mcap { path: String, source: mcap::McapError },
    #[error("{path} is not an MCAP file (missing the MCAP magic at its start)")]
    NotMcap { path: String },
    #[error("{path} is corrupt: {detail}")]
    Corrupt { path: String, detail: String },
    #[error("{path}: message {index} on {topic} does not decode: {detail}")]
    BadMessage { path: String, topic: String, index: usize, detail: String },
    #[error("encoding a message for {topic}: {detail}")]
    Encode { topic: &'static str, detail: String },
    #[error("recording metadata {field}: {why}")]
    InvalidMeta { field: &'static str, why: String },
    #[error("recorder config {field}: {why}")]
    InvalidConfig { field: &'static str, why: String },
    #[error("recorder thread: {0}")]
    Thread(String),
}

/// Who and what a recording is about (the `swab_task` metadata record).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingMeta {
    pub task_id: String,
    pub attempt: u32,
    pub plant: String,
    pub cell: String,
    pub site: String,
    /// Version of the Koopman model bundle the swab ran with (None: the cell's identified models).
    pub bundle_version: Option<u64>,
    /// Wall-clock time of the swab's first cycle, ns since the Unix epoch: message times are this plus the
    /// sample's time since the start.
    pub start_unix_ns: u64,
    /// The site frame's origin in the robot base frame, m: the site's (and pad's) outer corner, on the
    /// surface ([`messages::FRAME_SITE`]).
    pub site_origin_m: [f64; 3],
    /// Side of one pad cell, m (the pad grid's cell size).
    pub pad_cell_m: f64,
}

impl RecordingMeta {
    /// Checks the identifiers (the wire's rules: 1-64 of `[A-Za-z0-9_.-]`).
    pub fn validate(&self) -> Result<(), RecordError> {
        use swab_common::proto::validate_id;
        for (field, v) in
            [("task_id", &self.task_id), ("plant", &self.plant), ("cell", &self.cell), ("site", &self.site)]
        {
            validate_id(field, v).map_err(|e| RecordError::InvalidMeta { field, why: e.to_string() })?;
        }
        if !self.site_origin_m.iter().all(|v| v.is_finite()) {
            return Err(RecordError::InvalidMeta {
                field: "site_origin_m",
                why: format!("{:?} must be finite", self.site_origin_m),
            });
        }
        if !(self.pad_cell_m.is_finite() && self.pad_cell_m > 0.0) {
            return Err(RecordError::InvalidMeta {
                field: "pad_cell_m",
                why: format!("{} must be finite and > 0", self.pad_cell_m),
            });
        }
        Ok(())
    }

    /// The `swab_task` metadata record's keys (the writer adds `agent_version` and `pad_range_mn`).
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("task_id".into(), self.task_id.clone());
        m.insert("attempt".into(), self.attempt.to_string());
        m.insert("plant".into(), self.plant.clone());
        m.insert("cell".into(), self.cell.clone());
        m.insert("site".into(), self.site.clone());
        m.insert("bundle_version".into(), self.bundle_version.map(|v| v.to_string()).unwrap_or_default());
        m.insert("start_unix_ns".into(), self.start_unix_ns.to_string());
        let [x, y, z] = self.site_origin_m;
        m.insert("site_origin_m".into(), format!("{x},{y},{z}"));
        m.insert("pad_cell_m".into(), self.pad_cell_m.to_string());
        m
    }

    /// Reads a `swab_task` metadata record back; the error names the missing or malformed key.
    pub fn from_map(m: &BTreeMap<String, String>) -> Result<Self, String> {
        let get = |k: &str| m.get(k).cloned().ok_or_else(|| format!("missing key {k}"));
        let num = |k: &str| get(k)?.parse::<u64>().map_err(|e| format!("{k}: {e}"));
        let float = |k: &str, v: &str| v.parse::<f64>().map_err(|e| format!("{k}: {v:?}: {e}"));
        let bundle = get("bundle_version")?;
        let origin = get("site_origin_m")?;
        let xyz: Vec<f64> = origin.split(',').map(|v| float("site_origin_m", v)).collect::<Result<_, _>>()?;
        let site_origin_m: [f64; 3] = xyz
            .try_into()
            .map_err(|_| format!("site_origin_m: {origin:?} is not three comma-separated numbers"))?;
        Ok(RecordingMeta {
            task_id: get("task_id")?,
            attempt: num("attempt")? as u32,
            plant: get("plant")?,
            cell: get("cell")?,
            site: get("site")?,
            bundle_version: if bundle.is_empty() {
                None
            } else {
                Some(bundle.parse().map_err(|e| format!("bundle_version: {e}"))?)
            },
            start_unix_ns: num("start_unix_ns")?,
            site_origin_m,
            pad_cell_m: float("pad_cell_m", &get("pad_cell_m")?)?,
        })
    }
}

/// The file of task `task_id` in `dir`: `<dir>/<task_id>.mcap` (the name the coordinator's report expects).
pub fn recording_path(dir: &Path, task_id: &str) -> Result<PathBuf, RecordError> {
    swab_common::proto::validate_id("task_id", task_id)
        .map_err(|e| RecordError::InvalidMeta { field: "task_id", why: e.to_string() })?;
    Ok(dir.join(format!("{task_id}.mcap")))
}
