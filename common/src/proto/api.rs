//! The coordinator's API for `swabctl`: rounds, retries, fleet status and stored results.

use serde::{Deserialize, Serialize};

use super::{
    finite, validate_id, validate_plan, AgentStatus, ProtoError, ResultReport, RolloutView, Site, Validate,
};
use crate::plan::ZigzagSpec;

wire_messages!(DispatchRoundRequest, RetryRequest, ResultsQuery, RoundCommandRequest, ClearFaultRequest);

/// Which sites a round covers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlantSelection {
    pub plant: String,
    pub selection: SiteSelection,
}

/// `swabctl round dispatch`: a round is a set of sites across plants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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

impl Validate for DispatchRoundRequest {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum ApiReply<T> {
    Ok { proto: u32, body: T },
    Err { proto: u32, error: String },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DispatchRoundReply {
    pub round_id: String,
    pub tasks: usize,
}

/// The plant manager's decision on swabs cut short: each named task (and, with `round_id`, every incomplete
/// task of that round) is swabbed again as a new attempt. Only incomplete tasks can be retried; the request is
/// refused whole, naming the task, when one is unknown or not incomplete. The incomplete result stays stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RetryRequest {
    pub proto: u32,
    #[serde(default)]
    pub round_id: Option<String>,
    #[serde(default)]
    pub task_ids: Vec<String>,
}

/// `swabctl cell clear`: an operator clears a cell's latched fault, with a reason (recorded). The reply body
/// is the cell's [`super::ClearFaultReply`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ClearFaultRequest {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub reason: String,
}

impl Validate for ClearFaultRequest {
    fn validate(&self) -> Result<(), ProtoError> {
        super::validate_id("plant", &self.plant)?;
        super::validate_id("cell", &self.cell)?;
        super::cell::bounded_reason(&self.reason)
    }
}

impl Validate for RetryRequest {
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

/// Query on `swab/_coord/rounds`: list the rounds, show one, or cancel one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RoundCommandRequest {
    pub proto: u32,
    pub command: RoundCommand,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum RoundCommand {
    List,
    Show {
        round_id: String,
    },
    /// Withdraws the round's work not yet started: its tasks end `cancelled`; a swab already running
    /// finishes and its result is stored. The reason is recorded.
    Cancel {
        round_id: String,
        reason: String,
    },
}

impl Validate for RoundCommandRequest {
    fn validate(&self) -> Result<(), ProtoError> {
        match &self.command {
            RoundCommand::List => Ok(()),
            RoundCommand::Show { round_id } => validate_id("round_id", round_id),
            RoundCommand::Cancel { round_id, reason } => {
                validate_id("round_id", round_id)?;
                if reason.trim().is_empty() {
                    return Err(ProtoError::BadField {
                        field: "reason",
                        why: "say why the round is cancelled (it is recorded)".into(),
                    });
                }
                Ok(())
            }
        }
    }
}

/// One round and its progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RoundView {
    pub round_id: String,
    pub created_ms: u64,
    pub tasks: usize,
    /// Tasks per state (`pending`, `assigned`, `done`, `incomplete`, `unassignable`, `cancelled`).
    pub states: std::collections::BTreeMap<String, usize>,
    pub cancelled: Option<RoundCancellation>,
}

/// A round's cancellation, as recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RoundCancellation {
    pub reason: String,
    pub at_ms: u64,
}

/// Reply of `rounds`: newest first (one for `show` and `cancel`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RoundCommandReply {
    pub rounds: Vec<RoundView>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RetryReply {
    /// The tasks now pending again, in order.
    pub retried: Vec<String>,
}

/// One cell as the coordinator sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CellView {
    pub plant: String,
    pub cell: String,
    pub live: bool,
    pub last_status: Option<AgentStatus>,
    /// Attempts accepted by the cell whose result has not arrived.
    pub open_attempts: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FleetStatus {
    pub cells: Vec<CellView>,
    /// Tasks still waiting for a cell.
    pub pending_tasks: usize,
    /// Tasks offered to, queued on or running on a cell.
    #[serde(default)]
    pub assigned_tasks: usize,
    /// Tasks no live cell can take, with the reason; offered again when the fleet changes.
    #[serde(default)]
    pub unassignable: Vec<TaskIssue>,
    /// Assigned tasks whose open attempt is older than the coordinator's `stuck_after_ms`.
    #[serde(default)]
    pub stuck: Vec<TaskIssue>,
    /// Current bundle per tool type: (tool type, version).
    pub current_bundles: Vec<(String, u64)>,
    /// Model rollouts, newest first.
    #[serde(default)]
    pub rollouts: Vec<RolloutView>,
}

/// One task that needs a person's look: unassignable (why), or stuck on a cell (where, since when).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct TaskIssue {
    pub task_id: String,
    pub round_id: String,
    pub plant: String,
    pub site_id: String,
    /// The cell holding a stuck task's open attempt.
    #[serde(default)]
    pub cell: Option<String>,
    pub reason: String,
    /// Unix ms: when the task became unassignable, or when its open attempt was offered.
    pub since_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ResultsQuery {
    pub proto: u32,
    pub round_id: Option<String>,
}

impl Validate for ResultsQuery {}

/// A stored result, with the task's fate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct StoredResult {
    pub report: ResultReport,
    /// The coordinator had re-dispatched this attempt before its result arrived.
    pub superseded: bool,
    pub received_at_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ResultsReply {
    pub results: Vec<StoredResult>,
}
