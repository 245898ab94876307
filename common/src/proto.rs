//! The fleet's wire: versioned JSON messages (Zenoh encoding `application/json`) and their key expressions.
//!
//! Any Zenoh client can watch the fleet. Per robot cell, under `swab/<plant>/<cell>/`:
//!
//! | key                          | kind                      | payload                                  |
//! |------------------------------|---------------------------|------------------------------------------|
//! | `swab/<p>/<c>/alive`         | liveliness token          | none (present while the agent runs)      |
//! | `swab/<p>/<c>/status`        | put, on change and 1 Hz   | [`AgentStatus`]                          |
//! | `swab/<p>/<c>/assign`        | queryable (on the agent)  | query [`AssignRequest`], reply [`AssignReply`] |
//! | `swab/<p>/<c>/telemetry`     | put, decimated            | [`TelemetrySample`]                      |
//! | `swab/<p>/<c>/result`        | put, retried until acked  | [`ResultReport`]                         |
//! | `swab/<p>/<c>/result_ack`    | put (by the coordinator)  | [`ResultAck`]                            |
//! | `swab/<p>/<c>/learning`      | put, after each swab      | [`LearningStats`]                        |
//!
//! Per tool type, under `swab/_bundles/<tool>/`: `announce` (put, [`BundleAnnouncement`]) and `current`
//! (queryable on the coordinator; the reply is the signed bundle envelope of [`crate::bundle`]).
//! The coordinator's API for `swabctl` lives under `swab/_coord/` (see [`coord_key`]).
//!
//! Each agent also serves its swab recordings (MCAP files) on `swab/<p>/<c>/recordings/<task>`: a
//! queryable answering [`RecordingQuery`] with [`RecordingInfo`] (size, sha256) or one chunk of at most
//! [`RECORDING_CHUNK_MAX`] bytes (raw payload, [`RecordingChunk`] in the reply's attachment), and a
//! [`RecordingRefusal`] as an error reply.
//!
//! Every message carries `proto` = [`PROTO_VERSION`]; [`decode`] refuses other versions, malformed JSON and
//! messages that fail their own validation, naming the reason, so a bad message is refused alone.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::plan::{ZigzagPlan, ZigzagSpec};

/// The wire version every message carries in its `proto` field.
pub const PROTO_VERSION: u32 = 1;
/// The Zenoh encoding of every payload.
pub const ENCODING: &str = "application/json";
/// The root of every key expression.
pub const ROOT: &str = "swab";

/// Why a message or a key was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtoError {
    #[error("malformed JSON for {message}: {detail}")]
    Malformed { message: &'static str, detail: String },
    #[error("{message} has protocol version {found}, this build speaks {expected}")]
    Version { message: &'static str, found: u32, expected: u32 },
    #[error("invalid identifier {field} = {value:?}: {why}")]
    BadId { field: &'static str, value: String, why: &'static str },
    #[error("invalid field {field}: {why}")]
    BadField { field: &'static str, why: String },
}

/// A message of the wire: serialisable, with its own validation.
pub trait WireMessage: Serialize + DeserializeOwned {
    /// Name used in error messages.
    const NAME: &'static str;
    /// The `proto` field.
    fn proto(&self) -> u32;
    /// Field-level checks beyond what serde enforces.
    fn validate(&self) -> Result<(), ProtoError>;
}

/// Encodes a message as JSON bytes.
pub fn encode<M: WireMessage>(message: &M) -> Vec<u8> {
    // Serialising plain structs of strings and numbers cannot fail; non-finite floats become null,
    // which `validate` refuses on the receiving side.
    serde_json::to_vec(message).unwrap_or_default()
}

/// Decodes and validates a message; the error says what was wrong.
pub fn decode<M: WireMessage>(bytes: &[u8]) -> Result<M, ProtoError> {
    let message: M = serde_json::from_slice(bytes)
        .map_err(|e| ProtoError::Malformed { message: M::NAME, detail: e.to_string() })?;
    if message.proto() != PROTO_VERSION {
        return Err(ProtoError::Version {
            message: M::NAME,
            found: message.proto(),
            expected: PROTO_VERSION,
        });
    }
    message.validate()?;
    Ok(message)
}

/// Checks an identifier used as a key-expression chunk: 1-64 chars of `[A-Za-z0-9_.-]`, not starting with `_`
/// (reserved for `_bundles`, `_coord`).
pub fn validate_id(field: &'static str, value: &str) -> Result<(), ProtoError> {
    let bad = |why| Err(ProtoError::BadId { field, value: value.to_string(), why });
    if value.is_empty() || value.len() > 64 {
        return bad("must be 1 to 64 characters");
    }
    if value.starts_with('_') {
        return bad("must not start with '_' (reserved)");
    }
    if !value.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.') {
        return bad("only ASCII letters, digits, '_', '-' and '.' are allowed");
    }
    Ok(())
}

/// A plan is valid when it builds: geometry, reach, speeds and rate are checked by [`ZigzagPlan::new`].
fn validate_plan(plan: &ZigzagSpec) -> Result<(), ProtoError> {
    ZigzagPlan::new(plan.clone())
        .map(|_| ())
        .map_err(|e| ProtoError::BadField { field: "plan", why: e.to_string() })
}

fn finite(field: &'static str, value: f64) -> Result<(), ProtoError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ProtoError::BadField { field, why: format!("{value} is not finite") })
    }
}

fn non_empty(field: &'static str, value: &str) -> Result<(), ProtoError> {
    if value.is_empty() {
        Err(ProtoError::BadField { field, why: "must not be empty".into() })
    } else {
        Ok(())
    }
}

/// Key of one cell's channel, e.g. `cell_key("p1", "c2", Channel::Status)` = `swab/p1/c2/status`.
pub fn cell_key(plant: &str, cell: &str, channel: Channel) -> String {
    format!("{ROOT}/{plant}/{cell}/{}", channel.suffix())
}

/// The key expression matching a channel of every cell of every plant, e.g. `swab/*/*/status`.
pub fn all_cells_key(channel: Channel) -> String {
    format!("{ROOT}/*/*/{}", channel.suffix())
}

/// Parses `swab/<plant>/<cell>/<channel>` into (plant, cell, channel).
pub fn parse_cell_key(key: &str) -> Result<(String, String, Channel), ProtoError> {
    let bad = |why| Err(ProtoError::BadId { field: "key", value: key.to_string(), why });
    let parts: Vec<&str> = key.split('/').collect();
    if parts.len() != 4 || parts[0] != ROOT {
        return bad("expected swab/<plant>/<cell>/<channel>");
    }
    validate_id("plant", parts[1])?;
    validate_id("cell", parts[2])?;
    let Some(channel) = Channel::from_suffix(parts[3]) else {
        return bad("unknown channel");
    };
    Ok((parts[1].to_string(), parts[2].to_string(), channel))
}

/// Key under which bundles of a tool type are announced.
pub fn bundle_announce_key(tool_type: &str) -> String {
    format!("{ROOT}/_bundles/{tool_type}/announce")
}

/// Key of the queryable serving the current bundle of a tool type.
pub fn bundle_current_key(tool_type: &str) -> String {
    format!("{ROOT}/_bundles/{tool_type}/current")
}

/// Key of one coordinator API endpoint for `swabctl`, e.g. `swab/_coord/status`.
pub fn coord_key(endpoint: CoordEndpoint) -> String {
    format!("{ROOT}/_coord/{}", endpoint.suffix())
}

/// The per-cell channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    Alive,
    Status,
    Assign,
    Telemetry,
    Result,
    ResultAck,
    Learning,
}

impl Channel {
    const ALL: [Channel; 7] = [
        Channel::Alive,
        Channel::Status,
        Channel::Assign,
        Channel::Telemetry,
        Channel::Result,
        Channel::ResultAck,
        Channel::Learning,
    ];

    pub fn suffix(self) -> &'static str {
        match self {
            Channel::Alive => "alive",
            Channel::Status => "status",
            Channel::Assign => "assign",
            Channel::Telemetry => "telemetry",
            Channel::Result => "result",
            Channel::ResultAck => "result_ack",
            Channel::Learning => "learning",
        }
    }

    pub fn from_suffix(s: &str) -> Option<Channel> {
        Self::ALL.into_iter().find(|c| c.suffix() == s)
    }
}

/// The coordinator's API endpoints (queryables).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CoordEndpoint {
    /// Query [`DispatchRoundRequest`], reply [`DispatchRoundReply`].
    Dispatch,
    /// Reply [`FleetStatus`].
    Status,
    /// Query [`ResultsQuery`], reply [`ResultsReply`].
    Results,
    /// Query [`BundleCommand`], reply [`BundleCommandReply`].
    Bundles,
    /// Query [`ReconcileRequest`] from an agent at start, reply [`ReconcileReply`].
    Reconcile,
    /// Query [`RetryRequest`] from the plant manager, reply [`RetryReply`].
    Retry,
    /// Query [`ReportRequest`], reply [`RoundData`] or [`TaskLocation`] (what a round report needs).
    Report,
}

impl CoordEndpoint {
    pub fn suffix(self) -> &'static str {
        match self {
            CoordEndpoint::Dispatch => "round/dispatch",
            CoordEndpoint::Status => "status",
            CoordEndpoint::Results => "results",
            CoordEndpoint::Bundles => "bundles",
            CoordEndpoint::Reconcile => "reconcile",
            CoordEndpoint::Retry => "round/retry",
            CoordEndpoint::Report => "report",
        }
    }
}

/// A sampling site: a 10x10 cm surface in a plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Site {
    pub id: String,
    /// Hygienic zone 1 (food contact) to 4 (outside production).
    pub zone: u8,
    /// Human-readable location, e.g. "line 2, slicer guard".
    pub location: String,
    /// Swabbed area in cm^2 (100 for the standard 10x10 cm site).
    pub area_cm2: f64,
}

impl Site {
    pub fn validate(&self) -> Result<(), ProtoError> {
        validate_id("site.id", &self.id)?;
        if !(1..=4).contains(&self.zone) {
            return Err(ProtoError::BadField {
                field: "site.zone",
                why: format!("{} is not a hygienic zone 1-4", self.zone),
            });
        }
        finite("site.area_cm2", self.area_cm2)?;
        if self.area_cm2 <= 0.0 {
            return Err(ProtoError::BadField {
                field: "site.area_cm2",
                why: format!("{} must be positive", self.area_cm2),
            });
        }
        Ok(())
    }
}

/// A hash of a key that is stable across builds and machines (64-bit FNV-1a): for choices that every process
/// must make alike, e.g. a per-attempt simulation seed or which swabs go to the held-out learning pool.
pub fn stable_hash(key: &str) -> u64 {
    key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// The idempotency key of one attempt of a task: dispatch is at-least-once, its effect exactly-once.
pub fn idempotency_key(task_id: &str, attempt: u32) -> String {
    format!("{task_id}#{attempt}")
}

/// One swab to take: sent by the coordinator to a cell's assignment queryable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskAssignment {
    pub proto: u32,
    pub task_id: String,
    pub attempt: u32,
    /// Must equal [`idempotency_key`]`(task_id, attempt)`.
    pub idempotency_key: String,
    pub round_id: String,
    pub plant: String,
    pub cell: String,
    pub site: Site,
    /// The zigzag plan the cell follows (built and validated by [`crate::plan::ZigzagPlan::new`]).
    pub plan: ZigzagSpec,
    /// Target normal force in newtons.
    pub target_force_n: f64,
    pub tool_type: String,
    /// The lowest bundle version this task may run with (`None`: any verified bundle).
    pub min_bundle_version: Option<u64>,
}

impl WireMessage for TaskAssignment {
    const NAME: &'static str = "TaskAssignment";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("task_id", &self.task_id)?;
        validate_id("round_id", &self.round_id)?;
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("tool_type", &self.tool_type)?;
        let expected = idempotency_key(&self.task_id, self.attempt);
        if self.idempotency_key != expected {
            return Err(ProtoError::BadField {
                field: "idempotency_key",
                why: format!(
                    "{:?} does not match task and attempt (expected {expected:?})",
                    self.idempotency_key
                ),
            });
        }
        self.site.validate()?;
        finite("target_force_n", self.target_force_n)?;
        if self.target_force_n <= 0.0 {
            return Err(ProtoError::BadField {
                field: "target_force_n",
                why: format!("{} must be positive", self.target_force_n),
            });
        }
        validate_plan(&self.plan)?;
        Ok(())
    }
}

/// What the coordinator asks of a cell's assignment queryable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssignRequest {
    pub proto: u32,
    pub task: TaskAssignment,
}

impl WireMessage for AssignRequest {
    const NAME: &'static str = "AssignRequest";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        self.task.validate()
    }
}

/// Why a cell refused a task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Refusal {
    UnknownSite { site_id: String },
    BundleMissing { tool_type: String, required: Option<u64>, have: Option<u64> },
    Busy { queue_len: usize, capacity: usize },
    Faulted { fault: String },
    Malformed { detail: String },
    WrongCell { plant: String, cell: String },
}

/// The cell's answer to an [`AssignRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "decision", rename_all = "snake_case")]
pub enum AssignDecision {
    /// Durably queued (or already known: `duplicate`, the effect stays exactly-once).
    Accepted {
        queue_len: usize,
        duplicate: bool,
    },
    Refused(Refusal),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssignReply {
    pub proto: u32,
    /// Empty when the request was too malformed to read it.
    pub idempotency_key: String,
    pub decision: AssignDecision,
}

impl WireMessage for AssignReply {
    const NAME: &'static str = "AssignReply";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        Ok(())
    }
}

/// A task identified on the wire.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TaskRef {
    pub task_id: String,
    pub attempt: u32,
}

/// A bundle an agent runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleRef {
    pub tool_type: String,
    pub version: u64,
    pub payload_sha256: String,
}

/// A bundle an agent refused, and why (kept in status until a later bundle is accepted).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleRefusalReport {
    pub tool_type: String,
    pub version: Option<u64>,
    pub reason: String,
    pub at_ms: u64,
}

/// What a cell is doing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum CellState {
    Idle,
    Busy { task: TaskRef },
    Faulted { fault: String },
}

/// A cell's status: published on change and at 1 Hz.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentStatus {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub tool_type: String,
    /// Sites this cell can reach: the coordinator dispatches only these to it.
    pub sites: Vec<String>,
    pub state: CellState,
    pub queue_len: usize,
    pub queue_capacity: usize,
    /// Results not yet acknowledged by the coordinator.
    pub outbox_len: usize,
    pub bundle: Option<BundleRef>,
    pub bundle_refusal: Option<BundleRefusalReport>,
    /// Increases with every publication of this agent run.
    pub seq: u64,
    pub at_ms: u64,
}

impl WireMessage for AgentStatus {
    const NAME: &'static str = "AgentStatus";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("tool_type", &self.tool_type)?;
        for s in &self.sites {
            validate_id("sites[]", s)?;
        }
        Ok(())
    }
}

/// The numbers of one finished swab.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwabMetrics {
    /// Share of the site's pad cells touched, in percent.
    pub coverage_pct: f64,
    pub force_rmse_n: f64,
    /// Mean centroid error in millimetres.
    pub centroid_error_mm: f64,
    /// Fuzzy entropy of the centroid error series.
    pub fuzzy_en: f64,
    pub duration_s: f64,
}

impl SwabMetrics {
    pub fn validate(&self) -> Result<(), ProtoError> {
        finite("metrics.coverage_pct", self.coverage_pct)?;
        finite("metrics.force_rmse_n", self.force_rmse_n)?;
        finite("metrics.centroid_error_mm", self.centroid_error_mm)?;
        finite("metrics.fuzzy_en", self.fuzzy_en)?;
        finite("metrics.duration_s", self.duration_s)?;
        if !(0.0..=100.0).contains(&self.coverage_pct) {
            return Err(ProtoError::BadField {
                field: "metrics.coverage_pct",
                why: format!("{} outside 0-100", self.coverage_pct),
            });
        }
        if self.force_rmse_n < 0.0 || self.centroid_error_mm < 0.0 || self.duration_s < 0.0 {
            return Err(ProtoError::BadField {
                field: "metrics",
                why: "RMSE, centroid error and duration must be >= 0".into(),
            });
        }
        Ok(())
    }
}

/// How a swab ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum Outcome {
    Complete,
    /// Cut short (fault, agent restart mid-swab, ...): never redone silently, the manager decides.
    Incomplete {
        reason: String,
    },
}

/// The result of one attempt: kept in the agent's outbox until the coordinator acknowledges it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResultReport {
    pub proto: u32,
    pub task_id: String,
    pub attempt: u32,
    pub idempotency_key: String,
    pub round_id: String,
    pub plant: String,
    pub cell: String,
    pub site_id: String,
    /// Identifies the physical sample for the lab.
    pub sample_id: String,
    pub bundle_version: Option<u64>,
    pub started_at_ms: Option<u64>,
    pub finished_at_ms: u64,
    /// Present for complete swabs; may be absent for incomplete ones.
    pub metrics: Option<SwabMetrics>,
    pub outcome: Outcome,
}

impl WireMessage for ResultReport {
    const NAME: &'static str = "ResultReport";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("task_id", &self.task_id)?;
        validate_id("round_id", &self.round_id)?;
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("site_id", &self.site_id)?;
        non_empty("sample_id", &self.sample_id)?;
        if self.idempotency_key != idempotency_key(&self.task_id, self.attempt) {
            return Err(ProtoError::BadField {
                field: "idempotency_key",
                why: "does not match task and attempt".into(),
            });
        }
        match (&self.outcome, &self.metrics) {
            (Outcome::Complete, None) => {
                return Err(ProtoError::BadField {
                    field: "metrics",
                    why: "a complete swab must carry its metrics".into(),
                })
            }
            (Outcome::Incomplete { reason }, _) => non_empty("outcome.reason", reason)?,
            _ => {}
        }
        if let Some(m) = &self.metrics {
            m.validate()?;
        }
        Ok(())
    }
}

/// The coordinator's acknowledgement: sent only after the result is committed to its store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResultAck {
    pub proto: u32,
    pub idempotency_key: String,
    /// False when the result was already stored (a retried delivery).
    pub newly_stored: bool,
}

impl WireMessage for ResultAck {
    const NAME: &'static str = "ResultAck";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        non_empty("idempotency_key", &self.idempotency_key)
    }
}

/// Learning statistics of one swab (the EDMD accumulators per region); opaque until `koopman` fixes the type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearningStats {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub tool_type: String,
    pub task: TaskRef,
    pub bundle_version: Option<u64>,
    pub stats: serde_json::Value,
}

impl WireMessage for LearningStats {
    const NAME: &'static str = "LearningStats";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("tool_type", &self.tool_type)
    }
}

/// A decimated telemetry sample for live views (about 50 Hz of the 500 Hz loop).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TelemetrySample {
    pub proto: u32,
    pub task: TaskRef,
    /// Seconds since the swab started.
    pub t_s: f64,
    /// transit | approach | align | track | retract | faulted
    pub phase: String,
    pub force_n: f64,
    /// Force reference (0 outside force control).
    pub force_ref_n: f64,
    /// Pad centroid in the site frame, mm, when the pad sees contact.
    pub centroid_mm: Option<[f64; 2]>,
    pub roll_rad: f64,
}

impl WireMessage for TelemetrySample {
    const NAME: &'static str = "TelemetrySample";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        finite("t_s", self.t_s)?;
        finite("force_n", self.force_n)?;
        finite("force_ref_n", self.force_ref_n)?;
        if let Some(c) = self.centroid_mm {
            finite("centroid_mm[0]", c[0])?;
            finite("centroid_mm[1]", c[1])?;
        }
        finite("roll_rad", self.roll_rad)
    }
}

/// A new current bundle for a tool type: agents fetch it from [`bundle_current_key`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleAnnouncement {
    pub proto: u32,
    pub tool_type: String,
    pub version: u64,
    pub payload_sha256: String,
    /// A canary rollout: only this cell should fetch the bundle now; the others keep theirs.
    #[serde(default)]
    pub canary: Option<CellId>,
}

/// A cell of a plant.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellId {
    pub plant: String,
    pub cell: String,
}

/// The payload of a query on [`bundle_current_key`]: who asks, so that a canary cell gets the canary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleQuery {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
}

impl WireMessage for BundleQuery {
    const NAME: &'static str = "BundleQuery";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)
    }
}

/// A model rollout as the coordinator runs it: canary first, then everyone, or rolled back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutView {
    pub tool_type: String,
    pub version: u64,
    /// The bundle the fleet ran when the rollout began.
    pub from_version: u64,
    pub canary: CellId,
    /// canary | promoted | rolled_back
    pub state: String,
    /// Mean force RMSE (N) of the fleet's recent results before the canary, and of the canary's results.
    pub baseline_rmse_n: Option<f64>,
    pub canary_rmse_n: Option<f64>,
    pub canary_results: usize,
    pub note: String,
}

impl WireMessage for BundleAnnouncement {
    const NAME: &'static str = "BundleAnnouncement";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("tool_type", &self.tool_type)
    }
}

/// An agent asks, at start, which of its queued attempts the coordinator has superseded meanwhile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReconcileRequest {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub queued: Vec<String>,
}

impl WireMessage for ReconcileRequest {
    const NAME: &'static str = "ReconcileRequest";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReconcileReply {
    pub proto: u32,
    /// Idempotency keys the agent must drop from its queue (re-dispatched elsewhere while it was away).
    pub cancel: Vec<String>,
}

impl WireMessage for ReconcileReply {
    const NAME: &'static str = "ReconcileReply";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        Ok(())
    }
}

/// Which sites a round covers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "by", rename_all = "snake_case")]
pub enum SiteSelection {
    /// These sites, registered (or updated) in the store by the request.
    Sites { sites: Vec<Site> },
    /// Every known site of the plant in this hygienic zone.
    Zone { zone: u8 },
    /// Every known site of the plant.
    All,
}

/// One plant's part of a round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSelection {
    pub plant: String,
    pub selection: SiteSelection,
}

/// `swabctl round dispatch`: a round is a set of sites across plants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DispatchRoundRequest {
    pub proto: u32,
    /// Chosen by the coordinator when absent.
    pub round_id: Option<String>,
    pub plants: Vec<PlantSelection>,
    pub tool_type: String,
    pub target_force_n: f64,
    pub plan: ZigzagSpec,
    pub min_bundle_version: Option<u64>,
}

impl WireMessage for DispatchRoundRequest {
    const NAME: &'static str = "DispatchRoundRequest";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        if let Some(r) = &self.round_id {
            validate_id("round_id", r)?;
        }
        if self.plants.is_empty() {
            return Err(ProtoError::BadField {
                field: "plants",
                why: "a round needs at least one plant".into(),
            });
        }
        for p in &self.plants {
            validate_id("plants[].plant", &p.plant)?;
            match &p.selection {
                SiteSelection::Sites { sites } => {
                    for s in sites {
                        s.validate()?;
                    }
                }
                SiteSelection::Zone { zone } if !(1..=4).contains(zone) => {
                    return Err(ProtoError::BadField {
                        field: "selection.zone",
                        why: format!("{zone} is not a hygienic zone 1-4"),
                    })
                }
                _ => {}
            }
        }
        validate_id("tool_type", &self.tool_type)?;
        finite("target_force_n", self.target_force_n)?;
        if self.target_force_n <= 0.0 {
            return Err(ProtoError::BadField { field: "target_force_n", why: "must be positive".into() });
        }
        validate_plan(&self.plan)?;
        Ok(())
    }
}

/// Replies of the coordinator API: `Ok` with a body, or `Err` with the reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum ApiReply<T> {
    Ok { proto: u32, body: T },
    Err { proto: u32, error: String },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DispatchRoundReply {
    pub round_id: String,
    pub tasks: usize,
}

/// The plant manager's decision on swabs cut short: each named task (and, with `round_id`, every incomplete
/// task of that round) is swabbed again as a new attempt. Only incomplete tasks can be retried; the request is
/// refused whole, naming the task, when one is unknown or not incomplete. The incomplete result stays stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RetryRequest {
    pub proto: u32,
    #[serde(default)]
    pub round_id: Option<String>,
    #[serde(default)]
    pub task_ids: Vec<String>,
}

impl WireMessage for RetryRequest {
    const NAME: &'static str = "RetryRequest";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        if self.round_id.is_none() && self.task_ids.is_empty() {
            return Err(ProtoError::BadField {
                field: "task_ids",
                why: "name a round or at least one task to retry".into(),
            });
        }
        Ok(())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetryReply {
    /// The tasks now pending again, in order.
    pub retried: Vec<String>,
}

/// One cell as the coordinator sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellView {
    pub plant: String,
    pub cell: String,
    pub live: bool,
    pub last_status: Option<AgentStatus>,
    /// Attempts accepted by the cell whose result has not arrived.
    pub open_attempts: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FleetStatus {
    pub cells: Vec<CellView>,
    /// Tasks still waiting for a cell.
    pub pending_tasks: usize,
    /// Current bundle per tool type: (tool type, version).
    pub current_bundles: Vec<(String, u64)>,
    /// Model rollouts, newest first.
    #[serde(default)]
    pub rollouts: Vec<RolloutView>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResultsQuery {
    pub proto: u32,
    pub round_id: Option<String>,
}

impl WireMessage for ResultsQuery {
    const NAME: &'static str = "ResultsQuery";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        Ok(())
    }
}

/// A stored result, with the task's fate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredResult {
    pub report: ResultReport,
    /// The coordinator had re-dispatched this attempt before its result arrived.
    pub superseded: bool,
    pub received_at_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultsReply {
    pub results: Vec<StoredResult>,
}

/// `swabctl bundles ...`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum BundleCommand {
    List,
    /// Store a signed envelope (JSON of [`crate::bundle::SignedBundle`]).
    Publish {
        envelope: serde_json::Value,
    },
    Promote {
        tool_type: String,
        version: u64,
    },
    /// Re-issue the previously promoted payload under a new, higher version (agents refuse lower versions).
    Rollback {
        tool_type: String,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleCommandRequest {
    pub proto: u32,
    pub command: BundleCommand,
}

impl WireMessage for BundleCommandRequest {
    const NAME: &'static str = "BundleCommandRequest";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        match &self.command {
            BundleCommand::Promote { tool_type, .. } | BundleCommand::Rollback { tool_type } => {
                validate_id("tool_type", tool_type)
            }
            _ => Ok(()),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleListing {
    pub tool_type: String,
    pub version: u64,
    pub payload_sha256: String,
    pub current: bool,
    pub created_unix_s: i64,
    pub expires_unix_s: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleCommandReply {
    pub bundles: Vec<BundleListing>,
}

// ---- Swab recordings, served by each agent ------------------------------------------------------

/// The largest recording chunk an agent puts in one reply: recordings run to ~90 MB, and one reply per
/// MiB keeps every message small for routers and lets a client show progress and resume.
pub const RECORDING_CHUNK_MAX: u32 = 1 << 20;

/// Key of one task's recording on one cell: `swab/<plant>/<cell>/recordings/<task>`.
pub fn recording_key(plant: &str, cell: &str, task_id: &str) -> String {
    format!("{ROOT}/{plant}/{cell}/recordings/{task_id}")
}

/// The key expression an agent's recordings queryable is declared on: `swab/<plant>/<cell>/recordings/*`.
pub fn cell_recordings_key(plant: &str, cell: &str) -> String {
    format!("{ROOT}/{plant}/{cell}/recordings/*")
}

/// One task's recording on any cell of `plant` (`None`: of any plant), e.g. `swab/*/*/recordings/r1-0003`.
pub fn find_recording_key(plant: Option<&str>, task_id: &str) -> String {
    format!("{ROOT}/{}/*/recordings/{task_id}", plant.unwrap_or("*"))
}

/// Parses `swab/<plant>/<cell>/recordings/<task>` (no wildcards) into (plant, cell, task).
pub fn parse_recording_key(key: &str) -> Result<(String, String, String), ProtoError> {
    let parts: Vec<&str> = key.split('/').collect();
    if parts.len() != 5 || parts[0] != ROOT || parts[3] != "recordings" {
        return Err(ProtoError::BadId {
            field: "key",
            value: key.to_string(),
            why: "expected swab/<plant>/<cell>/recordings/<task>",
        });
    }
    validate_id("plant", parts[1])?;
    validate_id("cell", parts[2])?;
    validate_id("task_id", parts[4])?;
    Ok((parts[1].to_string(), parts[2].to_string(), parts[4].to_string()))
}

/// Which part of a recording a query asks for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "part", rename_all = "snake_case", deny_unknown_fields)]
pub enum RecordingPart {
    /// Size and digest: the reply is a [`RecordingInfo`] (JSON).
    Info,
    /// `len` bytes from `offset`: the reply's payload is the raw bytes (`application/octet-stream`, shorter
    /// at the end of the file) and its attachment a [`RecordingChunk`].
    Chunk { offset: u64, len: u32 },
}

/// The query payload on a recording key.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingQuery {
    pub proto: u32,
    pub part: RecordingPart,
}

impl WireMessage for RecordingQuery {
    const NAME: &'static str = "RecordingQuery";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        if let RecordingPart::Chunk { len, .. } = self.part {
            if len == 0 || len > RECORDING_CHUNK_MAX {
                return Err(ProtoError::BadField {
                    field: "part.len",
                    why: format!("{len} is outside 1..={RECORDING_CHUNK_MAX}"),
                });
            }
        }
        Ok(())
    }
}

fn sha256_field(field: &'static str, value: &str) -> Result<(), ProtoError> {
    if value.len() != 64 || !value.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)) {
        return Err(ProtoError::BadField { field, why: format!("{value:?} is not 64 lowercase hex digits") });
    }
    Ok(())
}

/// A recording as its agent has it on disk.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingInfo {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub task_id: String,
    /// File size, bytes.
    pub size: u64,
    /// sha256 of the whole file, lowercase hex: the client checks what it assembled against it.
    pub sha256: String,
    /// The largest chunk this agent serves.
    pub chunk_max: u32,
    /// Last modification of the file (Unix ms): picks the newest when several cells have one.
    pub modified_unix_ms: u64,
}

impl WireMessage for RecordingInfo {
    const NAME: &'static str = "RecordingInfo";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("task_id", &self.task_id)?;
        sha256_field("sha256", &self.sha256)?;
        if self.chunk_max == 0 || self.chunk_max > RECORDING_CHUNK_MAX {
            return Err(ProtoError::BadField {
                field: "chunk_max",
                why: format!("{} is outside 1..={RECORDING_CHUNK_MAX}", self.chunk_max),
            });
        }
        Ok(())
    }
}

/// The attachment of a chunk reply, describing its payload.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingChunk {
    pub proto: u32,
    pub task_id: String,
    pub offset: u64,
    /// Payload length, bytes.
    pub len: u32,
    /// The file's size when the chunk was read: a change between chunks means the file was rewritten.
    pub size: u64,
}

impl WireMessage for RecordingChunk {
    const NAME: &'static str = "RecordingChunk";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("task_id", &self.task_id)?;
        if self.len > RECORDING_CHUNK_MAX {
            return Err(ProtoError::BadField {
                field: "len",
                why: format!("{} exceeds {RECORDING_CHUNK_MAX}", self.len),
            });
        }
        if self.offset.checked_add(self.len as u64).is_none_or(|end| end > self.size) {
            return Err(ProtoError::BadField {
                field: "offset",
                why: format!("{} + {} runs past the file's {} bytes", self.offset, self.len, self.size),
            });
        }
        Ok(())
    }
}

/// Why an agent did not serve a recording.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum RecordingRefusalReason {
    /// No recording of this task on this cell.
    NotFound,
    /// The task is being swabbed: its recording is still being written.
    InProgress,
    /// A chunk past the end of the file.
    OutOfRange { offset: u64, size: u64 },
    /// The file exists but cannot be read.
    Unreadable { detail: String },
    /// The query itself was refused (bad key or payload).
    BadRequest { detail: String },
}

impl std::fmt::Display for RecordingRefusalReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NotFound => write!(f, "no recording of this task on this cell"),
            Self::InProgress => write!(f, "the swab is in progress; its recording is still being written"),
            Self::OutOfRange { offset, size } => write!(f, "offset {offset} is past the file's {size} bytes"),
            Self::Unreadable { detail } => write!(f, "the recording cannot be read: {detail}"),
            Self::BadRequest { detail } => write!(f, "bad request: {detail}"),
        }
    }
}

/// The error reply of a recordings queryable.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingRefusal {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    /// The task asked for (empty when the key named none).
    pub task_id: String,
    pub reason: RecordingRefusalReason,
}

impl WireMessage for RecordingRefusal {
    const NAME: &'static str = "RecordingRefusal";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)
    }
}

/// Incremental sha256 (lowercase hex) of a recording read or received in chunks.
#[derive(Debug, Clone, Default)]
pub struct Sha256Stream(sha2::Sha256);

impl Sha256Stream {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn update(&mut self, bytes: &[u8]) {
        sha2::Digest::update(&mut self.0, bytes);
    }
    pub fn finish_hex(self) -> String {
        hex::encode(sha2::Digest::finalize(self.0))
    }

    /// The sha256 of a whole file, read in 256 KiB blocks (a recording can be ~90 MB: never all in memory).
    pub fn of_file(path: &std::path::Path) -> std::io::Result<String> {
        use std::io::Read;
        let mut f = std::fs::File::open(path)?;
        let mut h = Self::new();
        let mut buf = vec![0u8; 256 * 1024];
        loop {
            let n = f.read(&mut buf)?;
            if n == 0 {
                return Ok(h.finish_hex());
            }
            h.update(&buf[..n]);
        }
    }
}

// ---- What a round report needs, served by the coordinator on `swab/_coord/report` ---------------

/// What a report query asks for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "query", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReportQuery {
    /// The round's tasks, sites and results: a [`RoundData`].
    Round { round_id: String },
    /// Where one task ran: a [`TaskLocation`].
    Task { task_id: String },
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportRequest {
    pub proto: u32,
    pub query: ReportQuery,
}

impl WireMessage for ReportRequest {
    const NAME: &'static str = "ReportRequest";
    fn proto(&self) -> u32 {
        self.proto
    }
    fn validate(&self) -> Result<(), ProtoError> {
        match &self.query {
            ReportQuery::Round { round_id } => validate_id("round_id", round_id),
            ReportQuery::Task { task_id } => validate_id("task_id", task_id),
        }
    }
}

/// One task of a round, with its site as registered (absent when the site was removed since).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundTask {
    pub task_id: String,
    pub plant: String,
    pub site_id: String,
    pub site: Option<Site>,
}

/// A round as a report sees it: every task (with or without a result) and every stored result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundData {
    pub round_id: String,
    pub tasks: Vec<RoundTask>,
    pub results: Vec<StoredResult>,
}

impl RoundData {
    /// The result that counts for a task: the latest attempt that was not superseded (else the latest).
    pub fn current_result(&self, task_id: &str) -> Option<&StoredResult> {
        current_result(&self.results, task_id)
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

/// Where a task ran: its round, plant and site, and its results (each names the cell).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskLocation {
    pub round_id: String,
    pub task: RoundTask,
    pub results: Vec<StoredResult>,
}

#[cfg(test)]
mod recording_tests {
    use super::*;

    #[test]
    fn recording_keys_build_and_parse_and_refuse_wildcards() {
        let k = recording_key("p1", "c2", "r1-0003");
        assert_eq!(k, "swab/p1/c2/recordings/r1-0003");
        assert_eq!(parse_recording_key(&k).unwrap(), ("p1".into(), "c2".into(), "r1-0003".into()));
        assert_eq!(cell_recordings_key("p1", "c2"), "swab/p1/c2/recordings/*");
        assert_eq!(find_recording_key(None, "t"), "swab/*/*/recordings/t");
        assert_eq!(find_recording_key(Some("p1"), "t"), "swab/p1/*/recordings/t");
        assert!(parse_recording_key("swab/*/*/recordings/t").is_err());
        assert!(parse_recording_key("swab/p/c/status").is_err());
        assert!(parse_recording_key("swab/p/c/recordings/t/x").is_err());
    }

    #[test]
    fn recording_messages_round_trip_and_bad_ones_are_named() {
        let q = RecordingQuery { proto: PROTO_VERSION, part: RecordingPart::Chunk { offset: 5, len: 1024 } };
        assert_eq!(decode::<RecordingQuery>(&encode(&q)).unwrap(), q);
        let q = RecordingQuery { proto: PROTO_VERSION, part: RecordingPart::Info };
        assert_eq!(String::from_utf8(encode(&q)).unwrap(), r#"{"proto":1,"part":{"part":"info"}}"#);
        let big = RecordingQuery {
            proto: PROTO_VERSION,
            part: RecordingPart::Chunk { offset: 0, len: RECORDING_CHUNK_MAX + 1 },
        };
        assert!(matches!(
            decode::<RecordingQuery>(&encode(&big)),
            Err(ProtoError::BadField { field: "part.len", .. })
        ));
        let c = RecordingChunk { proto: PROTO_VERSION, task_id: "t".into(), offset: 10, len: 5, size: 15 };
        assert_eq!(decode::<RecordingChunk>(&encode(&c)).unwrap(), c);
        let past = RecordingChunk { size: 14, ..c };
        assert!(matches!(
            decode::<RecordingChunk>(&encode(&past)),
            Err(ProtoError::BadField { field: "offset", .. })
        ));
        let mut h = Sha256Stream::new();
        h.update(b"ab");
        h.update(b"c");
        // FIPS 180-2 test vector for "abc".
        let abc = h.finish_hex();
        assert_eq!(abc, "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
        let info = RecordingInfo {
            proto: PROTO_VERSION,
            plant: "p".into(),
            cell: "c".into(),
            task_id: "t".into(),
            size: 3,
            sha256: abc,
            chunk_max: RECORDING_CHUNK_MAX,
            modified_unix_ms: 1,
        };
        assert_eq!(decode::<RecordingInfo>(&encode(&info)).unwrap(), info);
        let upper = RecordingInfo { sha256: info.sha256.to_uppercase(), ..info };
        assert!(matches!(
            decode::<RecordingInfo>(&encode(&upper)),
            Err(ProtoError::BadField { field: "sha256", .. })
        ));
    }

    #[test]
    fn report_requests_refuse_bad_ids() {
        let r = ReportRequest { proto: PROTO_VERSION, query: ReportQuery::Round { round_id: "r1".into() } };
        assert_eq!(decode::<ReportRequest>(&encode(&r)).unwrap(), r);
        let bad = ReportRequest { proto: PROTO_VERSION, query: ReportQuery::Task { task_id: "a/b".into() } };
        assert!(matches!(
            decode::<ReportRequest>(&encode(&bad)),
            Err(ProtoError::BadId { field: "task_id", .. })
        ));
        assert_eq!(coord_key(CoordEndpoint::Report), "swab/_coord/report");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn task() -> TaskAssignment {
        TaskAssignment {
            proto: PROTO_VERSION,
            task_id: "r1-t3".into(),
            attempt: 2,
            idempotency_key: idempotency_key("r1-t3", 2),
            round_id: "r1".into(),
            plant: "p1".into(),
            cell: "c1".into(),
            site: Site { id: "s-07".into(), zone: 1, location: "slicer guard".into(), area_cm2: 100.0 },
            plan: crate::plan::ZigzagSpec::default(),
            target_force_n: 8.0,
            tool_type: "sponge-a".into(),
            min_bundle_version: Some(3),
        }
    }

    #[test]
    fn task_round_trips_and_keys_parse() {
        let t = task();
        let back: TaskAssignment = decode(&encode(&t)).unwrap();
        assert_eq!(back, t);
        let key = cell_key("p1", "c1", Channel::ResultAck);
        assert_eq!(key, "swab/p1/c1/result_ack");
        assert_eq!(parse_cell_key(&key).unwrap(), ("p1".into(), "c1".into(), Channel::ResultAck));
        assert!(parse_cell_key("swab/_bundles/x/announce").is_err());
        assert_eq!(all_cells_key(Channel::Alive), "swab/*/*/alive");
    }

    #[test]
    fn malformed_tasks_are_refused_with_the_reason() {
        let mut t = task();
        t.site.zone = 5;
        assert!(matches!(
            decode::<TaskAssignment>(&encode(&t)),
            Err(ProtoError::BadField { field: "site.zone", .. })
        ));
        let mut t = task();
        t.idempotency_key = "r1-t3#1".into();
        assert!(matches!(
            decode::<TaskAssignment>(&encode(&t)),
            Err(ProtoError::BadField { field: "idempotency_key", .. })
        ));
        let mut t = task();
        t.target_force_n = f64::NAN; // serialises as null, which serde refuses for f64
        assert!(matches!(decode::<TaskAssignment>(&encode(&t)), Err(ProtoError::Malformed { .. })));
        let mut t = task();
        t.cell = "c/1".into();
        assert!(matches!(
            decode::<TaskAssignment>(&encode(&t)),
            Err(ProtoError::BadId { field: "cell", .. })
        ));
        let mut t = task();
        t.proto = 9;
        assert_eq!(
            decode::<TaskAssignment>(&encode(&t)),
            Err(ProtoError::Version { message: "TaskAssignment", found: 9, expected: 1 })
        );
        let mut v = serde_json::to_value(task()).unwrap();
        v["surprise"] = serde_json::json!(1);
        assert!(matches!(
            decode::<TaskAssignment>(v.to_string().as_bytes()),
            Err(ProtoError::Malformed { .. })
        ));
        assert!(matches!(decode::<TaskAssignment>(b"{not json"), Err(ProtoError::Malformed { .. })));
    }

    #[test]
    fn results_need_metrics_when_complete() {
        let mut r = ResultReport {
            proto: PROTO_VERSION,
            task_id: "t".into(),
            attempt: 0,
            idempotency_key: idempotency_key("t", 0),
            round_id: "r".into(),
            plant: "p".into(),
            cell: "c".into(),
            site_id: "s".into(),
            sample_id: "p-c-t-0".into(),
            bundle_version: Some(1),
            started_at_ms: Some(1),
            finished_at_ms: 2,
            metrics: None,
            outcome: Outcome::Complete,
        };
        assert!(matches!(
            decode::<ResultReport>(&encode(&r)),
            Err(ProtoError::BadField { field: "metrics", .. })
        ));
        r.outcome = Outcome::Incomplete { reason: "agent restarted mid-swab".into() };
        assert_eq!(decode::<ResultReport>(&encode(&r)).unwrap(), r);
        r.metrics = Some(SwabMetrics {
            coverage_pct: 101.0,
            force_rmse_n: 0.1,
            centroid_error_mm: 1.0,
            fuzzy_en: 0.2,
            duration_s: 9.0,
        });
        assert!(decode::<ResultReport>(&encode(&r)).is_err());
    }

    #[test]
    fn ids_refuse_wildcards_and_reserved_prefix() {
        for bad in ["", "*", "a/b", "_coord", "a$b", &"x".repeat(65)] {
            assert!(validate_id("plant", bad).is_err(), "{bad:?} accepted");
        }
        assert!(validate_id("plant", "plant-1.north_A").is_ok());
    }
}
