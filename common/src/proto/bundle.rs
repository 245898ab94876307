//! Model bundles on the wire: announcements, the current-bundle query, rollouts and `swabctl bundles`.

use serde::{Deserialize, Serialize};

#[cfg(doc)]
use super::bundle_current_key;
use super::{validate_id, BundleRef, ProtoError, Validate};

wire_messages!(BundleQuery, BundleUnchanged, BundleAnnouncement, BundleCommandRequest);

/// A new current bundle for a tool type: agents fetch it from [`bundle_current_key`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CellId {
    pub plant: String,
    pub cell: String,
}

/// The payload of a query on [`bundle_current_key`]: who asks, so that a canary cell gets the canary, and
/// which bundle it already has, so that it is not sent the same envelope again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BundleQuery {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    /// The newest bundle the asker holds (running or waiting to switch in): when it is the very one the
    /// coordinator would serve (same version and payload digest), the reply is a [`BundleUnchanged`].
    #[serde(default)]
    pub have: Option<BundleRef>,
}

impl Validate for BundleQuery {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        if let Some(h) = &self.have {
            validate_id("have.tool_type", &h.tool_type)?;
        }
        Ok(())
    }
}

/// The reply to a [`BundleQuery`] whose asker already holds the bundle it would be served: its version and
/// digest, in place of the envelope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BundleUnchanged {
    pub proto: u32,
    pub tool_type: String,
    pub version: u64,
    pub payload_sha256: String,
}

impl Validate for BundleUnchanged {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("tool_type", &self.tool_type)
    }
}

impl BundleUnchanged {
    /// Whether it confirms `have` (the asker's bundle) as the one to run.
    pub fn confirms(&self, have: Option<&BundleRef>) -> bool {
        have.is_some_and(|h| {
            (h.tool_type.as_str(), h.version, h.payload_sha256.as_str())
                == (self.tool_type.as_str(), self.version, self.payload_sha256.as_str())
        })
    }
}

/// A model rollout as the coordinator runs it: canary first, then everyone, or rolled back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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

impl Validate for BundleAnnouncement {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("tool_type", &self.tool_type)
    }
}

/// `swabctl bundles ...`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BundleCommandRequest {
    pub proto: u32,
    pub command: BundleCommand,
}

impl Validate for BundleCommandRequest {
    fn validate(&self) -> Result<(), ProtoError> {
        match &self.command {
            BundleCommand::Promote { tool_type, .. } | BundleCommand::Rollback { tool_type } => {
                validate_id("tool_type", tool_type)
            }
            _ => Ok(()),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BundleListing {
    pub tool_type: String,
    pub version: u64,
    pub payload_sha256: String,
    pub current: bool,
    pub created_unix_s: i64,
    pub expires_unix_s: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BundleCommandReply {
    pub bundles: Vec<BundleListing>,
}
