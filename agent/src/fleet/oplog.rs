//! The operator's log: one `tracing` event per thing a person on shift needs to know, each with the
//! `plant`, `cell` and (where there is one) `task` fields, so `journalctl -u swab-agent` answers "what did
//! the cell do, and why did it stop". Targets are `swab_agent::oplog` so a filter can keep just these.
//!
//! Events: a task started and ended (outcome, duration, coverage, force RMSE, centroid error), each phase
//! a swab went through, a fault (what, in which phase, the last trusted pose, what the cell did, what to
//! do next), a bundle accepted, refused or switched in, and every connection change (the Zenoh session
//! gaining or losing its last peer or router, the coordinator answering again or going silent). A task
//! received or refused is logged by the assignment handler.

use swab_common::proto::{Outcome, ResultReport, TaskAssignment, FAULT_NEXT_STEP};

use super::AgentConfig;
use crate::cell::swab::{FaultReport, SwabOutcome};

const TARGET: &str = "swab_agent::oplog";

/// The worker took `task` from the queue and the arm is about to move.
pub(super) fn task_started(cfg: &AgentConfig, task: &TaskAssignment, bundle: Option<u64>, queued: usize) {
    tracing::info!(
        target: TARGET, plant = %cfg.plant, cell = %cfg.cell, task = %task.task_id, attempt = task.attempt,
        round = %task.round_id, site = %task.site.id, target_force_n = task.target_force_n,
        bundle = bundle.map_or("none".to_string(), |v| format!("v{v}")), queued,
        "task started: swabbing site {} at {:.1} N", task.site.id, task.target_force_n
    );
}

/// The attempt's result is written to the outbox.
pub(super) fn task_ended(cfg: &AgentConfig, r: &ResultReport) {
    let duration_s =
        r.started_at_ms.map(|s| r.finished_at_ms.saturating_sub(s) as f64 / 1000.0).unwrap_or(0.0);
    let m = r.metrics.as_ref();
    let (coverage_pct, force_rmse_n, centroid_error_mm) =
        m.map_or((f64::NAN, f64::NAN, f64::NAN), |m| (m.coverage_pct, m.force_rmse_n, m.centroid_error_mm));
    let figures = m.map_or(String::new(), |m| {
        format!(
            ": coverage {:.1} %, force RMSE {:.2} N, centroid error {:.1} mm",
            m.coverage_pct, m.force_rmse_n, m.centroid_error_mm
        )
    });
    macro_rules! ended {
        ($level:ident, $outcome:expr, $($msg:tt)+) => {
            tracing::$level!(
                target: TARGET, plant = %cfg.plant, cell = %cfg.cell, task = %r.task_id, attempt = r.attempt,
                outcome = $outcome, duration_s, coverage_pct, force_rmse_n, centroid_error_mm,
                bundle = r.bundle_version.map_or("none".to_string(), |v| format!("v{v}")), $($msg)+
            )
        };
    }
    match &r.outcome {
        Outcome::Complete => ended!(info, "complete", "task ended complete in {duration_s:.1} s{figures}"),
        Outcome::Incomplete { reason } => {
            ended!(warn, "incomplete", "task ended incomplete after {duration_s:.1} s: {reason}{figures}")
        }
        Outcome::HandedBack { reason } => ended!(warn, "handed_back", "task handed back: {reason}"),
    }
    if let Some(why) = &r.canary_guard {
        tracing::warn!(
            target: TARGET, plant = %cfg.plant, cell = %cfg.cell, task = %r.task_id, attempt = r.attempt,
            "canary guard: {why}"
        );
    }
}

/// The phases the swab went through (logged once it ends: the 500 Hz loop does not log), then its fault.
pub(crate) fn swab_story(task: &TaskAssignment, out: &SwabOutcome) {
    for change in out.phases.iter() {
        tracing::info!(
            target: TARGET, plant = %task.plant, cell = %task.cell, task = %task.task_id, attempt = task.attempt,
            phase = ?change.phase, at_s = change.at_s,
            "phase {:?} at {:.2} s", change.phase, change.at_s
        );
    }
    if let Some(r) = &out.fault_report {
        fault(task, r);
    }
}

/// A fault that ended a swab: what, where, the last trusted pose, what was done, what to do next.
fn fault(task: &TaskAssignment, r: &FaultReport) {
    let pose = r.last_trusted.map_or("none".to_string(), |p| {
        format!("[{:.3}, {:.3}, {:.3}] m", p.position.x, p.position.y, p.position.z)
    });
    let aborted = matches!(r.fault, crate::cell::safety::Fault::Aborted);
    let next = if aborted {
        "none: the agent was stopping; the swab is reported incomplete"
    } else if r.fault.may_come_from_the_model() {
        "the fault may come from the model bundle: compare the swab's recording with the bundle's validation; \
         then clear the fault (swabctl cell clear PLANT CELL --reason TEXT)"
    } else {
        FAULT_NEXT_STEP
    };
    let level_warn = aborted;
    macro_rules! fault_event {
        ($level:ident) => {
            tracing::$level!(
                target: TARGET, plant = %task.plant, cell = %task.cell, task = %task.task_id,
                attempt = task.attempt, fault = %r.fault, phase = ?r.during, at_s = r.at_s,
                last_trusted_pose = %pose, action = r.action.describe(), next_step = next,
                "fault in {:?} at {:.2} s: {}; last trusted TCP {pose}; {}; next: {next}",
                r.during, r.at_s, r.fault, r.action.describe()
            )
        };
    }
    if level_warn {
        fault_event!(warn)
    } else {
        fault_event!(error)
    }
}

/// A fetched bundle verified and waiting for the next gap between swabs.
pub(super) fn bundle_accepted(cfg: &AgentConfig, version: u64, sha: &str) {
    tracing::info!(
        target: TARGET, plant = %cfg.plant, cell = %cfg.cell, tool_type = %cfg.tool_type, version, sha256 = sha,
        "bundle v{version} accepted (signature, tool type, validity checked): switched in before the next swab"
    );
}

/// A fetched bundle that did not verify: the cell keeps the one it runs.
pub(super) fn bundle_refused(cfg: &AgentConfig, version: Option<u64>, reason: &str, keeping: Option<u64>) {
    let version_text = version.map_or("(unreadable)".to_string(), |v| format!("v{v}"));
    let keeping = keeping.map_or("no bundle (the robot does not move)".to_string(), |v| format!("v{v}"));
    tracing::warn!(
        target: TARGET, plant = %cfg.plant, cell = %cfg.cell, tool_type = %cfg.tool_type,
        version = %version_text, reason,
        "bundle {version_text} refused: {reason}; keeping {keeping}; next: publish a bundle signed with the key \
         this cell pins ([agent] pinned_key) for tool type {}", cfg.tool_type
    );
}

/// The pending bundle became the one the swabs run.
pub(super) fn bundle_switched(cfg: &AgentConfig, version: u64) {
    tracing::info!(
        target: TARGET, plant = %cfg.plant, cell = %cfg.cell, tool_type = %cfg.tool_type, version,
        "bundle v{version} switched in: the next swab runs it"
    );
}

/// Connection changes, logged once per change.
#[derive(Debug, Default)]
pub(super) struct Presence {
    /// Whether the coordinator answered the last query (unknown before the first).
    coordinator: Option<bool>,
    /// Whether the session had at least one peer or router at the last look.
    zenoh: Option<bool>,
}

impl Presence {
    /// A query to the coordinator (`what`) was answered or not; returns whether it came back (answered
    /// after having been silent).
    pub fn coordinator(&mut self, cfg: &AgentConfig, answered: bool, what: &str) -> bool {
        if self.coordinator == Some(answered) {
            return false;
        }
        let came_back = answered && self.coordinator == Some(false);
        let first = self.coordinator.is_none();
        self.coordinator = Some(answered);
        if answered {
            tracing::info!(
                target: TARGET, plant = %cfg.plant, cell = %cfg.cell, connection = "coordinator", up = true,
                "coordinator seen (answered the {what})"
            );
        } else {
            tracing::warn!(
                target: TARGET, plant = %cfg.plant, cell = %cfg.cell, connection = "coordinator", up = false,
                "coordinator {} (no answer to the {what}): the cell runs its queue on its own and keeps its \
                 results on disk; next: check the coordinator service and the router",
                if first { "not answering" } else { "lost" }
            );
        }
        came_back
    }

    /// The session's links: `peers` peers and `routers` routers now; returns whether they came back (up
    /// after having been down).
    pub fn zenoh(&mut self, cfg: &AgentConfig, peers: usize, routers: usize) -> bool {
        let up = peers + routers > 0;
        if self.zenoh == Some(up) {
            return false;
        }
        let came_back = up && self.zenoh == Some(false);
        self.zenoh = Some(up);
        if up {
            tracing::info!(
                target: TARGET, plant = %cfg.plant, cell = %cfg.cell, connection = "zenoh", up = true, peers,
                routers, "Zenoh session up: {routers} routers, {peers} peers"
            );
        } else {
            tracing::warn!(
                target: TARGET, plant = %cfg.plant, cell = %cfg.cell, connection = "zenoh", up = false,
                "Zenoh session down: no router or peer reachable; next: check the network and the router \
                 ([zenoh] connect)"
            );
        }
        came_back
    }
}
