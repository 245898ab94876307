//! What a round report needs, served by the coordinator on `swab/_coord/report`.

use serde::{Deserialize, Serialize};

use super::{validate_id, ProtoError, SampleRecord, Site, StoredResult, Validate};

wire_messages!(ReportRequest);

// ---- What a round report needs, served by the coordinator on `swab/_coord/report` ---------------

/// What a report query asks for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "query", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReportQuery {
    /// The round's tasks, sites and results: a [`RoundData`].
    Round { round_id: String },
    /// Where one task ran: a [`TaskLocation`].
    Task { task_id: String },
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ReportRequest {
    pub proto: u32,
    pub query: ReportQuery,
}

impl Validate for ReportRequest {
    fn validate(&self) -> Result<(), ProtoError> {
        match &self.query {
            ReportQuery::Round { round_id } => validate_id("round_id", round_id),
            ReportQuery::Task { task_id } => validate_id("task_id", task_id),
        }
    }
}

/// One task of a round, with its site as registered (absent when the site was removed since).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RoundTask {
    pub task_id: String,
    pub plant: String,
    pub site_id: String,
    pub site: Option<Site>,
}

/// A round as a report sees it: every task (with or without a result) and every stored result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RoundData {
    pub round_id: String,
    pub tasks: Vec<RoundTask>,
    pub results: Vec<StoredResult>,
    /// Each result's sample record (quality verdict, custody, lab results), in task and attempt order.
    #[serde(default)]
    pub samples: Vec<SampleRecord>,
}

/// Where a task ran: its round, plant and site, and its results (each names the cell).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct TaskLocation {
    pub round_id: String,
    pub task: RoundTask,
    pub results: Vec<StoredResult>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{coord_key, decode, encode, CoordEndpoint, PROTO_VERSION};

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
