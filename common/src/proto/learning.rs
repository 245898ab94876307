//! One swab's learning statistics on `swab/<p>/<c>/learning`: the only binary message of the wire.
//!
//! ```text
//! offset  size  field
//! 0       4     magic "SWLM"
//! 4       4     header length h, u32 little-endian, 1..=HEADER_MAX
//! 8       h     header: JSON {proto, plant, cell, tool_type, task, bundle_version} (unknown fields refused)
//! 8 + h   rest  the statistics in their compact form (crate::region_stats::compact), kept as bytes
//! ```
//!
//! The seal ([`super::seal`]) covers every byte, the statistics included. The statistics are decoded once,
//! where they are merged ([`crate::region_stats::CompactLearning::decode`]); here only their size is bounded.

use serde::{Deserialize, Serialize};

use super::{validate_id, ProtoError, TaskRef, Validate, WireMessage};
use crate::region_stats::compact;

/// The first four bytes of a learning message.
pub const LEARNING_MAGIC: [u8; 4] = *b"SWLM";
/// Largest JSON header of a learning message.
pub const LEARNING_HEADER_MAX: usize = 4096;

/// Learning statistics of one swab: who sent them, for which attempt, and the compact sums.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LearningStats {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    pub tool_type: String,
    pub task: TaskRef,
    pub bundle_version: Option<u64>,
    /// The compact statistics ([`crate::region_stats::SwabLearning::to_compact`]).
    #[serde(skip)]
    pub stats: Vec<u8>,
}

/// The header as it travels (everything but the statistics).
#[derive(Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct Header {
    proto: u32,
    plant: String,
    cell: String,
    tool_type: String,
    task: TaskRef,
    bundle_version: Option<u64>,
}

impl Validate for LearningStats {
    fn validate(&self) -> Result<(), ProtoError> {
        validate_id("plant", &self.plant)?;
        validate_id("cell", &self.cell)?;
        validate_id("tool_type", &self.tool_type)?;
        if self.stats.is_empty() {
            return Err(ProtoError::BadField { field: "stats", why: "no statistics".into() });
        }
        Ok(())
    }
}

impl WireMessage for LearningStats {
    const NAME: &'static str = "LearningStats";
    const MAX_BYTES: usize = 8 + LEARNING_HEADER_MAX + compact::MAX_BYTES;

    fn proto(&self) -> u32 {
        self.proto
    }

    fn to_wire(&self) -> Vec<u8> {
        let header = Header {
            proto: self.proto,
            plant: self.plant.clone(),
            cell: self.cell.clone(),
            tool_type: self.tool_type.clone(),
            task: self.task.clone(),
            bundle_version: self.bundle_version,
        };
        let json = serde_json::to_vec(&header).unwrap_or_default();
        let mut out = Vec::with_capacity(8 + json.len() + self.stats.len());
        out.extend_from_slice(&LEARNING_MAGIC);
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&self.stats);
        out
    }

    fn from_wire(bytes: &[u8]) -> Result<Self, ProtoError> {
        let bad = |detail: String| ProtoError::Malformed { message: Self::NAME, detail };
        if bytes.len() < 8 || bytes[..4] != LEARNING_MAGIC {
            return Err(bad("not a learning message (no \"SWLM\" magic)".into()));
        }
        let h = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
        if h == 0 || h > LEARNING_HEADER_MAX || 8 + h > bytes.len() {
            return Err(bad(format!(
                "header length {h} (1 to {LEARNING_HEADER_MAX}, within the {} bytes)",
                bytes.len()
            )));
        }
        let header: Header =
            serde_json::from_slice(&bytes[8..8 + h]).map_err(|e| bad(format!("header: {e}")))?;
        Ok(LearningStats {
            proto: header.proto,
            plant: header.plant,
            cell: header.cell,
            tool_type: header.tool_type,
            task: header.task,
            bundle_version: header.bundle_version,
            stats: bytes[8 + h..].to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{decode, encode, PROTO_VERSION};

    fn message() -> LearningStats {
        LearningStats {
            proto: PROTO_VERSION,
            plant: "p".into(),
            cell: "c".into(),
            tool_type: "sponge".into(),
            task: TaskRef { task_id: "t".into(), attempt: 1 },
            bundle_version: Some(3),
            stats: vec![1, 2, 3, 255],
        }
    }

    #[test]
    fn a_learning_message_round_trips_with_its_bytes() {
        let m = message();
        let bytes = encode(&m);
        assert_eq!(&bytes[..4], b"SWLM");
        assert_eq!(bytes[bytes.len() - 4..], [1, 2, 3, 255]);
        assert_eq!(decode::<LearningStats>(&bytes).unwrap(), m);
    }

    #[test]
    fn malformed_learning_messages_are_refused_with_the_reason() {
        let good = encode(&message());
        let err = |b: &[u8]| decode::<LearningStats>(b).unwrap_err().to_string();
        assert!(err(b"{\"proto\":1}").contains("no \"SWLM\" magic"));
        let mut long_header = good.clone();
        long_header[4..8].copy_from_slice(&5000u32.to_le_bytes());
        assert!(err(&long_header).contains("header length 5000"));
        let mut cut = good.clone();
        cut.truncate(12);
        assert!(err(&cut).contains("header length"));
        let mut other = message();
        other.cell = "c/1".into();
        assert!(err(&encode(&other)).contains("cell"));
        let mut empty = message();
        empty.stats.clear();
        assert!(err(&encode(&empty)).contains("no statistics"));
        let mut version = message();
        version.proto = 7;
        assert!(err(&encode(&version)).contains("protocol version 7"));
        let huge = vec![0; LearningStats::MAX_BYTES + 1];
        assert!(matches!(decode::<LearningStats>(&huge), Err(ProtoError::TooLarge { .. })));
    }
}
