//! Swab recordings served by each agent: the info and chunk queries, their replies and refusals, and the
//! streaming sha256 a client checks what it assembled against.

use serde::{Deserialize, Serialize};

use super::{validate_id, ProtoError, Validate};

wire_messages!(RecordingQuery, RecordingInfo, RecordingChunk, RecordingRefusal);

/// The largest recording chunk an agent puts in one reply: recordings run to ~90 MB, and one reply per
/// MiB keeps every message small for routers and lets a client show progress and resume.
pub const RECORDING_CHUNK_MAX: u32 = 1 << 20;

/// Which part of a recording a query asks for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "part", rename_all = "snake_case", deny_unknown_fields)]
pub enum RecordingPart {
    /// Size and digest: the reply is a [`RecordingInfo`] (JSON).
    Info,
    /// `len` bytes from `offset`: the reply's payload is the raw bytes (`application/octet-stream`, shorter
    /// at the end of the file) and its attachment a [`RecordingChunk`].
    Chunk { offset: u64, len: u32 },
}

/// The query payload on a recording key.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RecordingQuery {
    pub proto: u32,
    pub part: RecordingPart,
}

impl Validate for RecordingQuery {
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
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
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

impl Validate for RecordingInfo {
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
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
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

impl Validate for RecordingChunk {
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
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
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
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RecordingRefusal {
    pub proto: u32,
    pub plant: String,
    pub cell: String,
    /// The task asked for (empty when the key named none).
    pub task_id: String,
    pub reason: RecordingRefusalReason,
}

impl Validate for RecordingRefusal {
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{decode, encode, PROTO_VERSION};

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
}
