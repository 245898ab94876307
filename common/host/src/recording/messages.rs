//! The recording's channels: topic names, JSON message types and their `jsonschema` schemas.
//!
//! Foxglove conventions (docs.foxglove.dev, "Message schemas"): JSON messages with a JSON Schema, the
//! message encoding `json`; time values are `{sec, nsec}` objects; well-known schemas are recognised by
//! their name (`foxglove.PoseInFrame`, `foxglove.RawImage`, `foxglove.Log`) and get Foxglove's native panels
//! (3D, Image, Log). Every custom message carries `timestamp` (wall time of the sample) and `t_s` (seconds
//! since the swab's first cycle) so the Plot panel can use either as its x axis.

use serde::{Deserialize, Serialize};
use swab_common::trace::{ControlMode, Phase};

pub const TOPIC_FORCE: &str = "/swab/force";
pub const TOPIC_ROLL: &str = "/swab/roll";
pub const TOPIC_TCP_POSE: &str = "/swab/tcp_pose";
pub const TOPIC_PHASE: &str = "/swab/phase";
pub const TOPIC_REGION: &str = "/swab/region";
pub const TOPIC_CENTROID: &str = "/swab/centroid";
pub const TOPIC_FUZZY: &str = "/swab/fuzzy_entropy";
pub const TOPIC_PAD_FRAME: &str = "/pad/frame";
pub const TOPIC_PAD_IMAGE: &str = "/pad/image";
pub const TOPIC_SAFETY: &str = "/safety/event";
pub const TOPIC_LOG: &str = "/log";

/// Every topic a recording has, in channel order.
pub const TOPICS: [&str; 11] = [
    TOPIC_FORCE,
    TOPIC_ROLL,
    TOPIC_TCP_POSE,
    TOPIC_PHASE,
    TOPIC_REGION,
    TOPIC_CENTROID,
    TOPIC_FUZZY,
    TOPIC_PAD_FRAME,
    TOPIC_PAD_IMAGE,
    TOPIC_SAFETY,
    TOPIC_LOG,
];

/// Name of the metadata record written at the start (task identity).
pub const META_TASK: &str = "swab_task";
/// Name of the metadata record written at the end (counts, drops, outcome); absent from a truncated file.
pub const META_END: &str = "swab_end";

/// Foxglove's time type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: u32,
    pub nsec: u32,
}

impl Time {
    pub fn from_nanos(ns: u64) -> Self {
        Time { sec: (ns / 1_000_000_000) as u32, nsec: (ns % 1_000_000_000) as u32 }
    }
    pub fn nanos(&self) -> u64 {
        self.sec as u64 * 1_000_000_000 + self.nsec as u64
    }
}

/// `/swab/force`: FSR force and its reference (0 in position-controlled phases, where the loop is off).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForceMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub measured_n: f64,
    pub reference_n: f64,
}

/// `/swab/roll`: the commanded roll angle theta about the tool's roll axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RollMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub roll_rad: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseMsg {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// `/swab/tcp_pose`: foxglove.PoseInFrame, the measured TCP in the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseInFrame {
    pub timestamp: Time,
    pub frame_id: String,
    pub pose: PoseMsg,
}

/// `/swab/phase`: phase and control mode, as names (State Transitions panel) and numbers (Plot panel).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub phase: Phase,
    pub phase_id: u8,
    pub mode: ControlMode,
    pub mode_id: u8,
}

/// `/swab/region`: the SA-KLQR region selected this cycle and the gain blend weight beta (eq. K blend).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub region: u32,
    pub beta: f64,
}

/// `/swab/centroid`: pad centroid (site frame, m), the plan's set-point and eq. D; on pad frames in contact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CentroidMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub x_m: f64,
    pub y_m: f64,
    pub plan_x_m: f64,
    pub plan_y_m: f64,
    pub error_m: f64,
    pub misaligned: bool,
    pub unstable: bool,
}

/// `/swab/fuzzy_entropy`: FuzzyEn of the D series, when a new D entered its window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FuzzyMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub fuzzy_en: f64,
}

/// `/pad/frame`: one 16x16 pad frame in calibrated units, `forces[row][col]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PadFrameMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub seq: u32,
    pub phase: Phase,
    pub rows: u32,
    pub cols: u32,
    pub forces: Vec<Vec<f32>>,
}

/// `/pad/image`: foxglove.RawImage of the same frame, `32FC1` little endian, one pixel per pad cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RawImage {
    pub timestamp: Time,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub encoding: String,
    pub step: u32,
    /// Base64 (Foxglove's JSON encoding of `bytes`).
    pub data: String,
}

/// `/safety/event`: a latched fault. `code` is stable across versions ([`fault_code`]); `detail` is the
/// fault's own fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyMsg {
    pub timestamp: Time,
    pub t_s: f64,
    pub phase: Phase,
    pub kind: String,
    pub code: u16,
    pub reason: String,
    pub detail: serde_json::Value,
}

/// `/log`: foxglove.Log, the safety events again, for Foxglove's Log panel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogMsg {
    pub timestamp: Time,
    /// foxglove.LogLevel: 4 = ERROR.
    pub level: u8,
    pub message: String,
    pub name: String,
    pub file: String,
    pub line: u32,
}

/// The stable number of a phase (`phase_id`).
pub fn phase_id(p: Phase) -> u8 {
    match p {
        Phase::Transit => 0,
        Phase::Approach => 1,
        Phase::Align => 2,
        Phase::Track => 3,
        Phase::Retract => 4,
        Phase::Faulted => 5,
    }
}

/// The stable number of a control mode (`mode_id`).
pub fn mode_id(m: ControlMode) -> u8 {
    match m {
        ControlMode::Position => 0,
        ControlMode::Force => 1,
        ControlMode::Hybrid => 2,
    }
}

const TIME_SCHEMA: &str = r#"{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}}"#;

fn object(title: &str, description: &str, props: &[(&str, String)], required: &[&str]) -> String {
    let props: serde_json::Map<String, serde_json::Value> = props
        .iter()
        .map(|(k, v)| (k.to_string(), serde_json::from_str(v).expect("schema fragments are valid JSON")))
        .collect();
    serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": required,
    })
    .to_string()
}

fn num(d: &str) -> String {
    serde_json::json!({"type": "number", "description": d}).to_string()
}
fn int(d: &str) -> String {
    serde_json::json!({"type": "integer", "minimum": 0, "description": d}).to_string()
}
fn boolean(d: &str) -> String {
    serde_json::json!({"type": "boolean", "description": d}).to_string()
}
fn string(d: &str) -> String {
    serde_json::json!({"type": "string", "description": d}).to_string()
}
fn time() -> String {
    TIME_SCHEMA.to_string()
}

fn vector3() -> String {
    serde_json::json!({"type":"object","title":"foxglove.Vector3","properties":{
        "x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}})
    .to_string()
}

/// (schema name, JSON Schema) of a topic's messages.
pub fn schema_for(topic: &str) -> Option<(&'static str, String)> {
    let t_s = || num("seconds since the swab's first cycle");
    Some(match topic {
        TOPIC_FORCE => (
            "swabfleet.Force",
            object(
                "swabfleet.Force",
                "FSR force and its reference, N",
                &[
                    ("timestamp", time()),
                    ("t_s", t_s()),
                    ("measured_n", num("calibrated FSR force, N")),
                    ("reference_n", num("force reference, N (0 while position-controlled)")),
                ],
                &["timestamp", "t_s", "measured_n", "reference_n"],
            ),
        ),
        TOPIC_ROLL => (
            "swabfleet.Roll",
            object(
                "swabfleet.Roll",
                "commanded roll about the tool's roll axis",
                &[("timestamp", time()), ("t_s", t_s()), ("roll_rad", num("roll angle theta, rad"))],
                &["timestamp", "t_s", "roll_rad"],
            ),
        ),
        TOPIC_TCP_POSE => (
            "foxglove.PoseInFrame",
            object(
                "foxglove.PoseInFrame",
                "measured TCP pose in the robot base frame",
                &[
                    ("timestamp", time()),
                    ("frame_id", string("frame of reference")),
                    (
                        "pose",
                        serde_json::json!({"type":"object","title":"foxglove.Pose","properties":{
                            "position": serde_json::from_str::<serde_json::Value>(&vector3()).expect("valid"),
                            "orientation": {"type":"object","title":"foxglove.Quaternion","properties":{
                                "x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}})
                        .to_string(),
                    ),
                ],
                &["timestamp", "frame_id", "pose"],
            ),
        ),
        TOPIC_PHASE => (
            "swabfleet.Phase",
            object(
                "swabfleet.Phase",
                "swab phase and control mode",
                &[
                    ("timestamp", time()),
                    ("t_s", t_s()),
                    (
                        "phase",
                        serde_json::json!({"type":"string","enum":["Transit","Approach","Align","Track","Retract","Faulted"]}).to_string(),
                    ),
                    ("phase_id", int("0 transit, 1 approach, 2 align, 3 track, 4 retract, 5 faulted")),
                    ("mode", serde_json::json!({"type":"string","enum":["Position","Force","Hybrid"]}).to_string()),
                    ("mode_id", int("0 position, 1 force, 2 hybrid")),
                ],
                &["timestamp", "t_s", "phase", "phase_id", "mode", "mode_id"],
            ),
        ),
        TOPIC_REGION => (
            "swabfleet.Region",
            object(
                "swabfleet.Region",
                "SA-KLQR region and gain blend weight",
                &[
                    ("timestamp", time()),
                    ("t_s", t_s()),
                    ("region", int("index of the selected region")),
                    ("beta", num("blend weight: K = (1 - beta) K_prev + beta K_selected")),
                ],
                &["timestamp", "t_s", "region", "beta"],
            ),
        ),
        TOPIC_CENTROID => (
            "swabfleet.Centroid",
            object(
                "swabfleet.Centroid",
                "pad centroid, its set-point and the error D (site frame)",
                &[
                    ("timestamp", time()),
                    ("t_s", t_s()),
                    ("x_m", num("centroid C_x, m")),
                    ("y_m", num("centroid C_y, m")),
                    ("plan_x_m", num("planned sponge x, m")),
                    ("plan_y_m", num("planned sponge y, m")),
                    ("error_m", num("centroid error D, m")),
                    ("misaligned", boolean("D over the regulation threshold")),
                    ("unstable", boolean("FuzzyEn over its threshold")),
                ],
                &["timestamp", "t_s", "x_m", "y_m", "plan_x_m", "plan_y_m", "error_m", "misaligned", "unstable"],
            ),
        ),
        TOPIC_FUZZY => (
            "swabfleet.FuzzyEntropy",
            object(
                "swabfleet.FuzzyEntropy",
                "Fuzzy Entropy of the centroid-error series",
                &[("timestamp", time()), ("t_s", t_s()), ("fuzzy_en", num("FuzzyEn of D (mm)"))],
                &["timestamp", "t_s", "fuzzy_en"],
            ),
        ),
        TOPIC_PAD_FRAME => (
            "swabfleet.PadFrame",
            object(
                "swabfleet.PadFrame",
                "one 16x16 pad frame, calibrated units, forces[row][col]",
                &[
                    ("timestamp", time()),
                    ("t_s", t_s()),
                    ("seq", int("device sequence number")),
                    ("phase", string("swab phase")),
                    ("rows", int("rows (pad y)")),
                    ("cols", int("columns (pad x)")),
                    (
                        "forces",
                        serde_json::json!({"type":"array","items":{"type":"array","items":{"type":"number"}}})
                            .to_string(),
                    ),
                ],
                &["timestamp", "t_s", "seq", "phase", "rows", "cols", "forces"],
            ),
        ),
        TOPIC_PAD_IMAGE => (
            "foxglove.RawImage",
            object(
                "foxglove.RawImage",
                "the pad frame as an image",
                &[
                    ("timestamp", time()),
                    ("frame_id", string("frame of reference")),
                    ("width", int("image width")),
                    ("height", int("image height")),
                    ("encoding", string("encoding of the raw image data")),
                    ("step", int("byte length of a row")),
                    ("data", serde_json::json!({"type":"string","contentEncoding":"base64"}).to_string()),
                ],
                &["timestamp", "frame_id", "width", "height", "encoding", "step", "data"],
            ),
        ),
        TOPIC_SAFETY => (
            "swabfleet.SafetyEvent",
            object(
                "swabfleet.SafetyEvent",
                "a fault latched by the safety envelope",
                &[
                    ("timestamp", time()),
                    ("t_s", t_s()),
                    ("phase", string("phase at the fault")),
                    ("kind", string("fault kind")),
                    ("code", int("stable reason code")),
                    ("reason", string("human-readable reason")),
                    ("detail", serde_json::json!({"description": "the fault's fields"}).to_string()),
                ],
                &["timestamp", "t_s", "phase", "kind", "code", "reason", "detail"],
            ),
        ),
        TOPIC_LOG => (
            "foxglove.Log",
            object(
                "foxglove.Log",
                "a log message",
                &[
                    ("timestamp", time()),
                    ("level", int("foxglove.LogLevel")),
                    ("message", string("log message")),
                    ("name", string("process or node name")),
                    ("file", string("file name")),
                    ("line", int("line number")),
                ],
                &["timestamp", "level", "message", "name", "file", "line"],
            ),
        ),
        _ => return None,
    })
}
