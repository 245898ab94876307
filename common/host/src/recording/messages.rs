//! The recording's channels: topic names, JSON message types and their `jsonschema` schemas, generated from
//! the types themselves ([`schema_for`], `schemars`) so a schema cannot drift from what is written.
//!
//! Foxglove conventions (docs.foxglove.dev, "Message schemas"): JSON messages with a JSON Schema, the
//! message encoding `json`, `bytes` as base64 strings, time values as `{sec, nsec}` objects; well-known
//! schemas are recognised by their name and get Foxglove's native panels: `foxglove.Grid` (the pad, in the
//! 3D panel, coloured by a colour map over [`PAD_RANGE_MN`]), `foxglove.FrameTransforms` (world -> site and
//! world -> tool), `foxglove.Log`. Every custom message carries `timestamp` (wall time of the sample) and
//! `t_s` (seconds since the swab's first cycle) so the Plot panel can use either as its x axis.
//!
//! Frames: [`FRAME_WORLD`] is the robot base frame (the cell's work frame); [`FRAME_SITE`] has its origin at
//! the site's (and the pad's) outer corner on the surface, axes parallel to the world's, x along the pad's
//! columns and y along its rows; [`FRAME_TOOL`] is the measured TCP.

use base64::Engine as _;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use swab_common::trace::{ControlMode, Phase};

pub const TOPIC_FORCE: &str = "/swab/force";
pub const TOPIC_ROLL: &str = "/swab/roll";
pub const TOPIC_PHASE: &str = "/swab/phase";
pub const TOPIC_REGION: &str = "/swab/region";
pub const TOPIC_CENTROID: &str = "/swab/centroid";
pub const TOPIC_FUZZY: &str = "/swab/fuzzy_entropy";
pub const TOPIC_TF: &str = "/tf";
pub const TOPIC_PAD_FRAME: &str = "/pad/frame";
pub const TOPIC_PAD_GRID: &str = "/pad/grid";
pub const TOPIC_SAFETY: &str = "/safety/event";
pub const TOPIC_LOG: &str = "/log";

/// Every topic a recording has, in channel order.
pub const TOPICS: [&str; 11] = [
    TOPIC_FORCE,
    TOPIC_ROLL,
    TOPIC_PHASE,
    TOPIC_REGION,
    TOPIC_CENTROID,
    TOPIC_FUZZY,
    TOPIC_TF,
    TOPIC_PAD_FRAME,
    TOPIC_PAD_GRID,
    TOPIC_SAFETY,
    TOPIC_LOG,
];

/// The robot base frame.
pub const FRAME_WORLD: &str = "world";
/// The site frame: origin at the site's outer corner on the surface (the pad's cell (0, 0) corner).
pub const FRAME_SITE: &str = "site";
/// The measured TCP.
pub const FRAME_TOOL: &str = "tool";

/// Name of the metadata record written at the start (task identity).
pub const META_TASK: &str = "swab_task";
/// Name of the metadata record written at the end (counts, drops, outcome); absent from a truncated file.
pub const META_END: &str = "swab_end";

/// The pad grid's one field: each cell's calibrated reading in thousandths of the pad calibration's unit
/// (N per cell under the default uniform 0.01-per-count gain), `UINT16` little endian.
pub const PAD_FIELD: &str = "force_mn";
/// The colour range a viewer maps the pad grid through, in [`PAD_FIELD`] units: 0 to 30 (calibrated) per
/// cell. Under the default gain a cell reads 0.01 per ADC count of its FSR divider, 4095 F / (1 + F) counts
/// for F newtons on the cell: a swab's loaded cells read ~10-25 (0.3-1.5 N), the unloaded ones their noise
/// floor (~0.03), and saturation is 40; so the contact patch spans the colour map without clipping. Stated in
/// the `swab_task` metadata (`pad_range_mn`) and in the shipped layout (deploy/foxglove/swab-layout.json).
pub const PAD_RANGE_MN: (u16, u16) = (0, 30000);

/// Decimals kept in the JSON of each kind of value: well below what the sensors resolve (the FSR's 12-bit
/// ADC is ~10 mN a count, the arm's repeatability ~30 um), and few enough digits that a swab's 500 Hz
/// channels compress to about half of what full `f64` precision (17 digits of noise) takes.
pub mod decimals {
    /// Forces, N: 0.1 mN.
    pub const FORCE: i32 = 4;
    /// Positions and the centroid, m: 1 um.
    pub const LENGTH: i32 = 6;
    /// Angles, rad: 1 urad.
    pub const ANGLE: i32 = 6;
    /// Quaternion components: 1e-7 (the norm stays within 2e-7 of 1).
    pub const QUATERNION: i32 = 7;
    /// Times since the swab's start, s: 1 us (the exact time is the message's `timestamp`).
    pub const TIME: i32 = 6;
    /// Dimensionless values (blend weight, FuzzyEn): 1e-6.
    pub const RATIO: i32 = 6;
}

/// `x` rounded to `decimals` decimal places (the double nearest that decimal, so JSON prints it short).
pub fn rounded(x: f64, decimals: i32) -> f64 {
    let scale = 10f64.powi(decimals);
    (x * scale).round() / scale
}

/// Foxglove's time type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "time")]
pub struct Time {
    pub sec: u32,
    #[schemars(range(max = 999_999_999))]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.Force")]
pub struct ForceMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    /// Calibrated FSR force, N.
    pub measured_n: f64,
    /// Force reference, N (0 while position-controlled).
    pub reference_n: f64,
}

/// `/swab/roll`: the commanded roll angle theta about the tool's roll axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.Roll")]
pub struct RollMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    /// Roll angle theta, rad.
    pub roll_rad: f64,
}

/// foxglove.Vector3.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.Vector3")]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// foxglove.Vector2.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.Vector2")]
pub struct Vector2 {
    pub x: f64,
    pub y: f64,
}

/// foxglove.Quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.Quaternion")]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Quaternion {
    pub const IDENTITY: Quaternion = Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 };
}

/// foxglove.Pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.Pose")]
pub struct PoseMsg {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// foxglove.FrameTransform: `child_frame_id`'s pose in `parent_frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.FrameTransform")]
pub struct FrameTransform {
    pub timestamp: Time,
    pub parent_frame_id: String,
    pub child_frame_id: String,
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `/tf`: foxglove.FrameTransforms. Every cycle: world -> tool (the measured TCP); with every pad frame
/// also world -> site, so a viewer that seeks anywhere has the site within 10 ms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.FrameTransforms")]
pub struct FrameTransforms {
    pub transforms: Vec<FrameTransform>,
}

/// `/swab/phase`: phase and control mode, as names (State Transitions panel) and numbers (Plot panel).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.Phase")]
pub struct PhaseMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    pub phase: Phase,
    /// 0 transit, 1 approach, 2 align, 3 track, 4 retract, 5 faulted.
    pub phase_id: u8,
    pub mode: ControlMode,
    /// 0 position, 1 force, 2 hybrid.
    pub mode_id: u8,
}

/// `/swab/region`: the SA-KLQR region selected this cycle and the gain blend weight beta (eq. K blend).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.Region")]
pub struct RegionMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    /// Index of the selected region.
    pub region: u32,
    /// Blend weight: K = (1 - beta) K_prev + beta K_selected.
    pub beta: f64,
}

/// `/swab/centroid`: pad centroid (site frame, m), the plan's set-point and eq. D; on pad frames in contact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.Centroid")]
pub struct CentroidMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    /// Centroid C_x, site frame, m.
    pub x_m: f64,
    /// Centroid C_y, site frame, m.
    pub y_m: f64,
    /// Planned sponge x, site frame, m.
    pub plan_x_m: f64,
    /// Planned sponge y, site frame, m.
    pub plan_y_m: f64,
    /// Centroid error D, m.
    pub error_m: f64,
    /// D over the regulation threshold.
    pub misaligned: bool,
    /// FuzzyEn over its threshold.
    pub unstable: bool,
}

/// `/swab/fuzzy_entropy`: FuzzyEn of the D series, when a new D entered its window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.FuzzyEntropy")]
pub struct FuzzyMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    /// FuzzyEn of D (mm).
    pub fuzzy_en: f64,
}

/// `/pad/frame`: what a pad frame is beside its cells (those are on `/pad/grid`, at the same log time):
/// device sequence number, phase and the frame's total and peak load, plottable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.PadFrame")]
pub struct PadFrameMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    /// Device sequence number.
    pub seq: u32,
    pub phase: Phase,
    /// Sum of the cells' calibrated load, N.
    pub total_n: f64,
    /// The most loaded cell, N.
    pub peak_n: f64,
}

/// foxglove.NumericType, as its number (`UINT16` = 3).
pub const NUMERIC_UINT16: u8 = 3;

/// foxglove.PackedElementField.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.PackedElementField")]
pub struct PackedElementField {
    pub name: String,
    pub offset: u32,
    /// foxglove.NumericType.
    #[serde(rename = "type")]
    pub numeric_type: u8,
}

/// `/pad/grid`: foxglove.Grid, one pad frame in the site frame: cell (row, col) at
/// `(col + 0.5, row + 0.5) * cell_size`, row-major, each cell one [`PAD_FIELD`] (UINT16, thousandths of
/// the calibrated unit).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.Grid")]
pub struct GridMsg {
    pub timestamp: Time,
    pub frame_id: String,
    /// The grid's corner in `frame_id`.
    pub pose: PoseMsg,
    pub column_count: u32,
    pub cell_size: Vector2,
    /// Bytes between rows in `data`.
    pub row_stride: u32,
    /// Bytes between cells within a row.
    pub cell_stride: u32,
    pub fields: Vec<PackedElementField>,
    /// Cell data, base64 (Foxglove's JSON encoding of `bytes`).
    #[schemars(extend("contentEncoding" = "base64"))]
    pub data: String,
}

/// Why a pad grid does not decode.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GridError {
    #[error("grid data is not base64: {0}")]
    Base64(String),
    #[error("grid layout {detail}: expected one UINT16 field \"force_mn\" at offset 0, cell stride 2")]
    Layout { detail: String },
    #[error("grid data has {got} bytes, {rows} rows of {row_stride} need {need}")]
    Length { got: usize, rows: usize, row_stride: usize, need: usize },
}

/// A calibrated cell reading in thousandths for the grid: rounded, clamped to the UINT16 range (saturation
/// reads 40.95 under the default gain; a negative calibrated value is noise below zero load).
pub fn to_millinewtons(n: f32) -> u16 {
    if n.is_finite() {
        (n as f64 * 1e3).round().clamp(0.0, u16::MAX as f64) as u16
    } else {
        0
    }
}

impl GridMsg {
    /// The grid of a `rows` x `cols` frame `forces[row][col]` (N), with cells `cell_m` square.
    pub fn pad<R: AsRef<[f32]>>(timestamp: Time, forces: &[R], cell_m: f64, bytes: &mut Vec<u8>) -> Self {
        let cols = forces.first().map(|r| r.as_ref().len()).unwrap_or(0);
        bytes.clear();
        for row in forces {
            for v in row.as_ref() {
                bytes.extend_from_slice(&to_millinewtons(*v).to_le_bytes());
            }
        }
        GridMsg {
            timestamp,
            frame_id: FRAME_SITE.into(),
            pose: PoseMsg { position: Vector3 { x: 0.0, y: 0.0, z: 0.0 }, orientation: Quaternion::IDENTITY },
            column_count: cols as u32,
            cell_size: Vector2 { x: cell_m, y: cell_m },
            row_stride: (cols * 2) as u32,
            cell_stride: 2,
            fields: vec![PackedElementField {
                name: PAD_FIELD.into(),
                offset: 0,
                numeric_type: NUMERIC_UINT16,
            }],
            data: base64::engine::general_purpose::STANDARD.encode(bytes),
        }
    }

    /// The cells back, `cells[row][col]` in calibrated units (a thousandth's resolution).
    pub fn cells_n(&self) -> Result<Vec<Vec<f32>>, GridError> {
        let field_ok = matches!(&self.fields[..], [f] if f.name == PAD_FIELD && f.offset == 0
            && f.numeric_type == NUMERIC_UINT16);
        if !field_ok || self.cell_stride != 2 || self.row_stride != self.column_count * 2 {
            return Err(GridError::Layout {
                detail: format!(
                    "fields {:?}, cell stride {}, row stride {} for {} columns",
                    self.fields, self.cell_stride, self.row_stride, self.column_count
                ),
            });
        }
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(&self.data)
            .map_err(|e| GridError::Base64(e.to_string()))?;
        let row_stride = self.row_stride as usize;
        if row_stride == 0 || bytes.len() % row_stride != 0 {
            return Err(GridError::Length {
                got: bytes.len(),
                rows: bytes.len() / row_stride.max(1),
                row_stride,
                need: (bytes.len() / row_stride.max(1) + 1) * row_stride,
            });
        }
        Ok(bytes
            .chunks(row_stride)
            .map(|row| {
                row.chunks(2).map(|b| (u16::from_le_bytes([b[0], b[1]]) as f64 / 1e3) as f32).collect()
            })
            .collect())
    }
}

/// `/safety/event`: a latched fault. `code` is stable across versions (`fault_code` in the agent);
/// `detail` is the fault's own fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "swabfleet.SafetyEvent")]
pub struct SafetyMsg {
    pub timestamp: Time,
    /// Seconds since the swab's first cycle.
    pub t_s: f64,
    /// Phase at the fault.
    pub phase: Phase,
    /// Fault kind (its variant name).
    pub kind: String,
    /// Stable reason code.
    pub code: u16,
    /// Human-readable reason.
    pub reason: String,
    /// The fault's fields.
    pub detail: serde_json::Value,
}

/// `/log`: foxglove.Log, the safety events again, for Foxglove's Log panel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "foxglove.Log")]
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

/// A type's JSON Schema as one self-contained document (draft 2020-12, subschemas inlined: Foxglove reads
/// a channel's schema alone, without `$ref` resolution).
pub fn inline_schema<T: JsonSchema>() -> serde_json::Value {
    schemars::generate::SchemaSettings::draft2020_12()
        .with(|s| s.inline_subschemas = true)
        .into_generator()
        .into_root_schema_for::<T>()
        .to_value()
}

/// (schema name, JSON Schema) of a topic's messages, generated from its type.
pub fn schema_for(topic: &str) -> Option<(&'static str, serde_json::Value)> {
    fn named<T: JsonSchema>(name: &'static str) -> (&'static str, serde_json::Value) {
        (name, inline_schema::<T>())
    }
    Some(match topic {
        TOPIC_FORCE => named::<ForceMsg>("swabfleet.Force"),
        TOPIC_ROLL => named::<RollMsg>("swabfleet.Roll"),
        TOPIC_PHASE => named::<PhaseMsg>("swabfleet.Phase"),
        TOPIC_REGION => named::<RegionMsg>("swabfleet.Region"),
        TOPIC_CENTROID => named::<CentroidMsg>("swabfleet.Centroid"),
        TOPIC_FUZZY => named::<FuzzyMsg>("swabfleet.FuzzyEntropy"),
        TOPIC_TF => named::<FrameTransforms>("foxglove.FrameTransforms"),
        TOPIC_PAD_FRAME => named::<PadFrameMsg>("swabfleet.PadFrame"),
        TOPIC_PAD_GRID => named::<GridMsg>("foxglove.Grid"),
        TOPIC_SAFETY => named::<SafetyMsg>("swabfleet.SafetyEvent"),
        TOPIC_LOG => named::<LogMsg>("foxglove.Log"),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_is_named_after_its_title_and_the_grid_round_trips() {
        for topic in TOPICS {
            let (name, schema) = schema_for(topic).expect("a schema");
            assert_eq!(schema["title"], name, "{topic}");
            assert_eq!(schema["type"], "object", "{topic}");
            assert!(!schema.to_string().contains("$ref"), "{topic}: inlined");
        }
        let (_, grid) = schema_for(TOPIC_PAD_GRID).unwrap();
        assert_eq!(grid["properties"]["data"]["contentEncoding"], "base64");
        let forces = [[0.0f32, 0.25, 1.2345], [-0.1, f32::NAN, 70.0]];
        let g = GridMsg::pad(Time::from_nanos(5), &forces, 0.01, &mut Vec::new());
        assert_eq!((g.column_count, g.row_stride, g.cell_stride), (3, 6, 2));
        // A thousandth's resolution: rounded, clamped at 0 and at 65.535, NaN as 0.
        assert_eq!(g.cells_n().unwrap(), vec![vec![0.0, 0.25, 1.235], vec![0.0, 0.0, 65.535]]);
        let bad = GridMsg { cell_stride: 4, ..g.clone() };
        assert!(matches!(bad.cells_n(), Err(GridError::Layout { .. })));
        let short = GridMsg { data: "AAAA".into(), ..g };
        assert!(matches!(short.cells_n(), Err(GridError::Length { got: 3, .. })));
    }
}
