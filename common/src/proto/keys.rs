//! Key expressions: the per-cell channels, bundles, the coordinator's API and recordings, and the
//! identifiers and hashes every process derives alike from task keys.

use super::{validate_id, ProtoError, ROOT};
#[cfg(doc)]
use super::{
    BundleCommand, BundleCommandReply, DispatchRoundReply, DispatchRoundRequest, FleetStatus, ReconcileReply,
    ReconcileRequest, ReportRequest, ResultsQuery, ResultsReply, RetryReply, RetryRequest, RoundData,
    TaskLocation,
};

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
    /// Queryable on the agent: the coordinator relays an operator's fault clearing ([`super::ClearFaultCommand`]).
    Clear,
}

impl Channel {
    /// Every per-cell channel.
    pub const ALL: [Channel; 8] = [
        Channel::Alive,
        Channel::Status,
        Channel::Assign,
        Channel::Telemetry,
        Channel::Result,
        Channel::ResultAck,
        Channel::Learning,
        Channel::Clear,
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
            Channel::Clear => "clear",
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
    /// Query [`RoundCommandRequest`] from the plant manager, reply [`RoundCommandReply`].
    Rounds,
    /// Query [`ReportRequest`], reply [`RoundData`] or [`TaskLocation`] (what a round report needs).
    Report,
    /// Query [`super::ClearFaultRequest`] from an operator, reply [`super::ClearFaultReply`].
    ClearFault,
    /// Query [`super::SampleCommandRequest`], reply [`super::SampleCommandReply`] (sample records, lab results).
    Samples,
    /// Query [`super::SitesQuery`], reply [`super::SitesReply`] (sites with history and trend).
    Sites,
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
            CoordEndpoint::Rounds => "rounds",
            CoordEndpoint::Report => "report",
            CoordEndpoint::ClearFault => "cell/clear",
            CoordEndpoint::Samples => "samples",
            CoordEndpoint::Sites => "sites",
        }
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

#[cfg(test)]
mod tests {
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
}
