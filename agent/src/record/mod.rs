//! Swab recordings Foxglove opens: one MCAP file per task (chunked, zstd), written off the real-time thread.
//!
//! Layout: [`tap`] (the real-time end: fixed-size `Copy` samples into a bounded lock-free queue, drops
//! counted), [`writer`] (tap events to MCAP messages; [`spawn_recorder`] runs it on its own thread),
//! [`messages`] and [`reader`] (the format itself, in `swab_host::recording`, shared with the coordinator;
//! docs/protocols.md, "Recordings", describes its channels and frames).
//!
//! Wiring: `let (tap, rx) = record::tap(DEFAULT_TAP_CAPACITY);` give `tap` to
//! [`crate::cell::swab::SwabTask::with_tap`], `spawn_recorder(&path, &meta, rx, &cfg)?` before the swab
//! starts, and `handle.finish(Some(&outcome))?` after it ends.

pub mod tap;
pub mod writer;

pub use swab_host::recording::{
    messages, reader, recording_path, ChannelInfo, PadFrame, RawMessage, RecordError, Recording,
    RecordingMeta, SwabSeries, TOPICS,
};
pub use tap::{tap, CycleSample, PadSample, SafetySample, Tap, TapEvent, TapReceiver, DEFAULT_TAP_CAPACITY};
pub use writer::{spawn_recorder, RecorderConfig, RecorderHandle, RecordingSummary, RecordingWriter};

/// A fault's kind (its variant name) and a reason code that stays fixed across releases, so dashboards and
/// the coordinator can group faults without parsing messages.
pub fn fault_code(f: &crate::cell::safety::Fault) -> (&'static str, u16) {
    use crate::cell::safety::Fault::*;
    match f {
        Stale { .. } => ("Stale", 1),
        NonFinite { .. } => ("NonFinite", 2),
        ForceLimit { .. } => ("ForceLimit", 3),
        RollLimit { .. } => ("RollLimit", 4),
        Workspace { .. } => ("Workspace", 5),
        Saturated { .. } => ("Saturated", 6),
        ModelMismatch { .. } => ("ModelMismatch", 7),
        RobotSafety { .. } => ("RobotSafety", 8),
        Device { .. } => ("Device", 9),
        NoContact => ("NoContact", 10),
        AlignmentTimeout => ("AlignmentTimeout", 11),
        Controller => ("Controller", 12),
        Aborted => ("Aborted", 13),
    }
}
