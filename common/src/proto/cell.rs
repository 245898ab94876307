//! What an agent and the coordinator say about one cell: its sites, assignments, status, results,
//! telemetry and the start-up reconciliation (learning statistics: [`super::learning`]).

use serde::{Deserialize, Serialize};

use super::{finite, idempotency_key, non_empty, validate_id, validate_plan, ProtoError, Validate};
use crate::plan::ZigzagSpec;

wire_messages!(
    TaskAssignment,
    AssignRequest,
    AssignReply,
    AgentStatus,
    ResultReport,
    ResultAck,
    // A pad frame of 256 cells as JSON: ~3 KiB.
    TelemetrySample = 64 << 10,
    ReconcileRequest,
    ReconcileReply,
    ClearFaultCommand,
    ClearFaultReply
);

/// A sampling site: a 10x10 cm surface in a plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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

/// One swab to take: sent by the coordinator to a cell's assignment queryable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
    /// Unix ms after which the cell must refuse this offer ([`Refusal::Expired`]): an offer delivered late
    /// (a paused cell, a slow link) is never queued. `None`: no deadline (a coordinator before deadlines).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offer_deadline_ms: Option<u64>,
}

impl Validate for TaskAssignment {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AssignRequest {
    pub proto: u32,
    pub task: TaskAssignment,
}

impl Validate for AssignRequest {
    fn validate(&self) -> Result<(), ProtoError> {
        if self.task.proto != super::PROTO_VERSION {
            return Err(ProtoError::Version {
                message: "TaskAssignment (in AssignRequest)",
                found: self.task.proto,
                expected: super::PROTO_VERSION,
            });
        }
        self.task.validate()
    }
}

/// Why a cell refused a task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Refusal {
    UnknownSite {
        site_id: String,
    },
    BundleMissing {
        tool_type: String,
        required: Option<u64>,
        have: Option<u64>,
    },
    Busy {
        queue_len: usize,
        capacity: usize,
    },
    Faulted {
        fault: String,
    },
    Malformed {
        detail: String,
    },
    WrongCell {
        plant: String,
        cell: String,
    },
    /// The offer arrived after its `offer_deadline_ms`.
    Expired {
        deadline_ms: u64,
        now_ms: u64,
    },
}

/// The cell's answer to an [`AssignRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "decision", rename_all = "snake_case")]
pub enum AssignDecision {
    /// Durably queued (or already known: `duplicate`, the effect stays exactly-once).
    Accepted {
        queue_len: usize,
        duplicate: bool,
    },
    Refused(Refusal),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AssignReply {
    pub proto: u32,
    /// Empty when the request was too malformed to read it.
    pub idempotency_key: String,
    pub decision: AssignDecision,
}

impl Validate for AssignReply {}

/// A task identified on the wire.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
pub struct TaskRef {
    pub task_id: String,
    pub attempt: u32,
}

/// A bundle an agent runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BundleRef {
    pub tool_type: String,
    pub version: u64,
    pub payload_sha256: String,
}

/// A bundle an agent refused, and why (kept in status until a later bundle is accepted).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BundleRefusalReport {
    pub tool_type: String,
    pub version: Option<u64>,
    pub reason: String,
    pub at_ms: u64,
}

/// What a cell is doing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum CellState {
    Idle,
    Busy {
        task: TaskRef,
    },
    /// A safety fault latched: the cell starts no swab (its queue is handed back) until a person clears it.
    Faulted {
        fault: String,
        /// When it latched, Unix ms.
        #[serde(default)]
        since_ms: Option<u64>,
        /// The swab it latched in.
        #[serde(default)]
        task: Option<TaskRef>,
        /// What a person should do.
        #[serde(default)]
        next_step: Option<String>,
    },
}

/// What the status of a faulted cell tells a person to do.
pub const FAULT_NEXT_STEP: &str =
    "inspect the cell and the tool (the swab's recording shows what happened); \
     when it is safe, clear the fault: swabctl cell clear PLANT CELL --reason TEXT (or restart the agent)";

/// A cell's status: published on change and at 1 Hz.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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

impl Validate for AgentStatus {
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

/// The numbers of one finished swab, as its result carries them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ResultMetrics {
    /// Share of the site's pad cells touched, in percent.
    pub coverage_pct: f64,
    pub force_rmse_n: f64,
    /// Mean centroid error in millimetres.
    pub centroid_error_mm: f64,
    /// Fuzzy entropy of the centroid error series.
    pub fuzzy_en: f64,
    pub duration_s: f64,
}

impl ResultMetrics {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum Outcome {
    Complete,
    /// Cut short (fault, agent restart mid-swab, ...): never redone silently, the manager decides.
    Incomplete {
        reason: String,
    },
    /// Never started: the cell gives the task back (its fault latched before the swab began), so the
    /// coordinator offers it again to a cell that can take it. Carries no metrics and no start time.
    HandedBack {
        reason: String,
    },
}

/// The result of one attempt: kept in the agent's outbox until the coordinator acknowledges it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
    pub metrics: Option<ResultMetrics>,
    pub outcome: Outcome,
    /// Set when the swab started on a bundle on trial (`bundle_version`: a new bundle's first swabs on the
    /// cell) and the canary guard, tighter than the safety envelope, stopped it: why. The cell retracted,
    /// redid the swab on its previous bundle (whose swab the outcome and metrics are) and runs the
    /// previous bundle until a newer one comes. The coordinator rolls a canary with such a result back.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub canary_guard: Option<String>,
}

impl Validate for ResultReport {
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
            (Outcome::HandedBack { reason }, metrics) => {
                non_empty("outcome.reason", reason)?;
                if metrics.is_some() || self.started_at_ms.is_some() {
                    return Err(ProtoError::BadField {
                        field: "outcome",
                        why: "a task handed back was never started: no metrics, no start time".into(),
                    });
                }
            }
            _ => {}
        }
        if let Some(m) = &self.metrics {
            m.validate()?;
        }
        if let Some(g) = &self.canary_guard {
            non_empty("canary_guard", g)?;
            if self.bundle_version.is_none() {
                return Err(ProtoError::BadField {
                    field: "canary_guard",
                    why: "a guarded swab names the bundle on trial in bundle_version".into(),
                });
            }
        }
        Ok(())
    }
}

/// The coordinator's acknowledgement: sent only after the result is committed to its store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ResultAck {
    pub proto: u32,
    pub idempotency_key: String,
    /// False when the result was already stored (a retried delivery).
    pub newly_stored: bool,
}

impl Validate for ResultAck {
    fn validate(&self) -> Result<(), ProtoError> {
        non_empty("idempotency_key", &self.idempotency_key)
    }
}

/// A decimated telemetry sample for live views (about 50 Hz of the 500 Hz loop), published while the swab
/// runs. `seq` counts the task attempt's samples from 0 without gaps: a gap at the receiver is a loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TelemetrySample {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub task: TaskRef,
    /// Per task attempt, from 0, one up per sample published.
    pub seq: u64,
    /// Wall clock (UTC, ms since the Unix epoch) when the sample left the loop's queue.
    pub wall_ms: u64,
    /// Seconds since the swab started (the loop's own clock).
    pub t_s: f64,
    /// transit | approach | align | track | retract | faulted
    pub phase: String,
    pub force_n: f64,
    /// Force reference (0 outside force control).
    pub force_ref_n: f64,
    /// Pad centroid in the site frame, mm, when the pad sees contact.
    pub centroid_mm: Option<[f64; 2]>,
    /// Centroid error (the paper's eq. D), mm, when the pad sees contact.
    pub centroid_error_mm: Option<f64>,
    pub roll_rad: f64,
    /// The last pad frame, calibrated N per cell, row-major ([`TELEMETRY_PAD_CELLS`]^2 values, row along
    /// the pad's y axis), on every few samples only (about 10 Hz); `None` on the others.
    pub pad_n: Option<Vec<f32>>,
}

/// Cells along one side of the pad in [`TelemetrySample::pad_n`].
pub const TELEMETRY_PAD_CELLS: usize = crate::contact::PAD_CELLS;

impl Validate for TelemetrySample {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("task.task_id", &self.task.task_id)?;
        finite("t_s", self.t_s)?;
        finite("force_n", self.force_n)?;
        finite("force_ref_n", self.force_ref_n)?;
        if let Some(c) = self.centroid_mm {
            finite("centroid_mm[0]", c[0])?;
            finite("centroid_mm[1]", c[1])?;
        }
        if let Some(e) = self.centroid_error_mm {
            finite("centroid_error_mm", e)?;
        }
        if let Some(pad) = &self.pad_n {
            let want = TELEMETRY_PAD_CELLS * TELEMETRY_PAD_CELLS;
            if pad.len() != want {
                return Err(ProtoError::BadField {
                    field: "pad_n",
                    why: format!("{} values where the pad has {want} cells", pad.len()),
                });
            }
            if let Some(i) = pad.iter().position(|v| !v.is_finite()) {
                return Err(ProtoError::BadField { field: "pad_n", why: format!("cell {i} is not finite") });
            }
        }
        finite("roll_rad", self.roll_rad)
    }
}

/// The coordinator relays an operator's clearing of a cell's latched fault (a query on
/// `swab/<plant>/<cell>/clear`, sealed by the coordinator; the reply is a [`ClearFaultReply`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ClearFaultCommand {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    /// The enrolled operator who asked, as the coordinator verified.
    pub operator: String,
    pub reason: String,
}

impl Validate for ClearFaultCommand {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("operator", &self.operator)?;
        bounded_reason(&self.reason)
    }
}

/// A person's reason for an action: 1 to 500 characters.
pub(super) fn bounded_reason(reason: &str) -> Result<(), ProtoError> {
    if reason.trim().is_empty() || reason.chars().count() > 500 {
        return Err(ProtoError::BadField { field: "reason", why: "must be 1 to 500 characters".into() });
    }
    Ok(())
}

/// The cell's answer to a [`ClearFaultCommand`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ClearFaultReply {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    /// The fault that was cleared; `None` when the cell was not faulted.
    pub cleared: Option<String>,
}

impl Validate for ClearFaultReply {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)
    }
}

/// An agent asks, at start, which of its queued attempts the coordinator has superseded meanwhile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ReconcileRequest {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub queued: Vec<String>,
}

impl Validate for ReconcileRequest {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ReconcileReply {
    pub proto: u32,
    /// Idempotency keys the agent must drop from its queue (re-dispatched elsewhere while it was away).
    pub cancel: Vec<String>,
}

impl Validate for ReconcileReply {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{
        all_cells_key, cell_key, decode, encode, parse_cell_key, Channel, DEFAULT_MAX_BYTES, PROTO_VERSION,
    };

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
            offer_deadline_ms: None,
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

    /// Task `t`'s first attempt on cell `p/c`, started at 1 ms and finished at 2 ms.
    fn result(metrics: Option<ResultMetrics>, outcome: Outcome) -> ResultReport {
        ResultReport {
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
            metrics,
            outcome,
            canary_guard: None,
        }
    }

    #[test]
    fn results_need_metrics_when_complete() {
        let mut r = result(None, Outcome::Complete);
        assert!(matches!(
            decode::<ResultReport>(&encode(&r)),
            Err(ProtoError::BadField { field: "metrics", .. })
        ));
        r.outcome = Outcome::Incomplete { reason: "agent restarted mid-swab".into() };
        assert_eq!(decode::<ResultReport>(&encode(&r)).unwrap(), r);
        r.metrics = Some(ResultMetrics {
            coverage_pct: 101.0,
            force_rmse_n: 0.1,
            centroid_error_mm: 1.0,
            fuzzy_en: 0.2,
            duration_s: 9.0,
        });
        assert!(decode::<ResultReport>(&encode(&r)).is_err());
    }

    #[test]
    fn oversized_payloads_are_refused_unread_and_inner_versions_checked() {
        let huge = vec![b' '; DEFAULT_MAX_BYTES + 1];
        assert!(matches!(decode::<AssignRequest>(&huge), Err(ProtoError::TooLarge { .. })));
        let mut inner = task();
        inner.proto = 7;
        let req = AssignRequest { proto: PROTO_VERSION, task: inner };
        assert!(matches!(decode::<AssignRequest>(&encode(&req)), Err(ProtoError::Version { found: 7, .. })));
        let ok = AssignRequest { proto: PROTO_VERSION, task: task() };
        assert_eq!(decode::<AssignRequest>(&encode(&ok)).unwrap(), ok);
    }

    #[test]
    fn a_task_handed_back_was_never_started() {
        let reason = "not started: the cell's fault latched".to_string();
        let mut r = result(None, Outcome::HandedBack { reason });
        assert!(matches!(
            decode::<ResultReport>(&encode(&r)),
            Err(ProtoError::BadField { field: "outcome", .. })
        ));
        r.started_at_ms = None;
        assert_eq!(decode::<ResultReport>(&encode(&r)).unwrap(), r);
        r.outcome = Outcome::HandedBack { reason: String::new() };
        assert!(decode::<ResultReport>(&encode(&r)).is_err(), "a hand-back names its reason");
    }

    #[test]
    fn a_result_keeps_its_wire_form() {
        let r = result(
            Some(ResultMetrics {
                coverage_pct: 90.0,
                force_rmse_n: 0.1,
                centroid_error_mm: 1.0,
                fuzzy_en: 0.2,
                duration_s: 9.0,
            }),
            Outcome::Complete,
        );
        let expected = concat!(
            r#"{"proto":1,"task_id":"t","attempt":0,"idempotency_key":"t#0","round_id":"r","plant":"p","#,
            r#""cell":"c","site_id":"s","sample_id":"p-c-t-0","bundle_version":1,"started_at_ms":1,"#,
            r#""finished_at_ms":2,"metrics":{"coverage_pct":90.0,"force_rmse_n":0.1,"centroid_error_mm":1.0,"#,
            r#""fuzzy_en":0.2,"duration_s":9.0},"outcome":{"outcome":"complete"}}"#
        );
        assert_eq!(String::from_utf8(encode(&r)).unwrap(), expected);
    }
}
