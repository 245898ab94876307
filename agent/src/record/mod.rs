//! Swab recordings Foxglove opens: one MCAP file per task (chunked, zstd), written off the real-time thread.
//!
//! Layout: [`tap`] (the real-time end: fixed-size `Copy` samples into a bounded lock-free queue, drops
//! counted), [`writer`] (tap events to MCAP messages; [`spawn_recorder`] runs it on its own thread),
//! [`messages`] (topics, JSON message types and their `jsonschema` schemas), [`reader`] (channels,
//! metadata and typed messages back; truncated files are read up to the cut and flagged).
//!
//! Wiring: `let (tap, rx) = record::tap(DEFAULT_TAP_CAPACITY);` give `tap` to
//! [`crate::cell::swab::SwabTask::with_tap`], `spawn_recorder(&path, &meta, rx, &cfg)?` before the swab
//! starts, and `handle.finish(Some(&outcome))?` after it ends.

pub mod messages;
pub mod reader;
pub mod tap;
pub mod writer;

pub use messages::{fault_code, TOPICS};
pub use reader::{ChannelInfo, RawMessage, Recording, SwabSeries};
pub use tap::{tap, CycleSample, PadSample, SafetySample, Tap, TapEvent, TapReceiver, DEFAULT_TAP_CAPACITY};
pub use writer::{
    recording_path, spawn_recorder, RecorderConfig, RecorderHandle, RecordingMeta, RecordingSummary,
    RecordingWriter,
};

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
