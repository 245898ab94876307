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
//! | `swab/<p>/<c>/clear`         | queryable (on the agent)  | query [`ClearFaultCommand`], reply [`ClearFaultReply`] |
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
//! [`LearningStats`] alone is binary: a small JSON header and the compact statistics
//! ([`crate::region_stats::compact`]); docs/protocols.md gives its layout.
//!
//! Every message carries `proto` = [`PROTO_VERSION`]; [`decode`] refuses other versions, malformed JSON and
//! messages that fail their own validation, naming the reason, so a bad message is refused alone.
//!
//! Layout: [`keys`] (key expressions), [`cell`] (agent and coordinator about one cell), [`bundle`]
//! (model bundles), [`api`] (the coordinator's API), [`recording`] (recordings), [`report`] (round reports), [`samples`] (sample records, lab results, site histories),
//! [`seal`] (who sent a message: the ed25519 seal in a state-changing message's attachment),
//! [`schemas`] (the JSON Schema of every message, shipped in docs/schemas/ for clients in other languages).
//! Every item is re-exported here: callers write `proto::X`.

use serde::de::DeserializeOwned;
use serde::Serialize;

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
    #[error("{message} of {size} bytes refused unread: the limit is {limit} bytes")]
    TooLarge { message: &'static str, size: usize, limit: usize },
}

/// Field-level checks of a message beyond what serde enforces (none by default).
pub trait Validate {
    fn validate(&self) -> Result<(), ProtoError> {
        Ok(())
    }
}

/// A message of the wire: serialisable, versioned, with its own validation. Implemented by
/// `wire_messages!` for structs with a `proto: u32` field, named by their type.
pub trait WireMessage: Serialize + DeserializeOwned + Validate {
    /// Name used in error messages.
    const NAME: &'static str;
    /// The `proto` field.
    fn proto(&self) -> u32;
    /// The largest encoding [`decode`] parses; anything longer is refused before parsing.
    const MAX_BYTES: usize = DEFAULT_MAX_BYTES;
    /// The bytes on the wire: JSON unless the message specifies its own form ([`LearningStats`]).
    fn to_wire(&self) -> Vec<u8> {
        // Serialising plain structs of strings and numbers cannot fail; non-finite floats become null,
        // which `validate` refuses on the receiving side.
        serde_json::to_vec(self).unwrap_or_default()
    }
    /// Parses [`Self::to_wire`]'s form; [`decode`] checks the size before and the version and fields after.
    fn from_wire(bytes: &[u8]) -> Result<Self, ProtoError> {
        serde_json::from_slice(bytes)
            .map_err(|e| ProtoError::Malformed { message: Self::NAME, detail: e.to_string() })
    }
}

/// A message's size limit unless it states its own: every message is a few KiB (a 500-site round request
/// ~60 KiB; one swab's learning statistics ~18 KiB per region).
pub const DEFAULT_MAX_BYTES: usize = 1 << 20;

/// Implements [`WireMessage`] for message structs: the name is the type's, the version its `proto` field.
/// `Type = LIMIT` states the message's own size limit in bytes.
macro_rules! wire_messages {
    ($($ty:ident $(= $max:expr)?),+ $(,)?) => {
        $(impl $crate::proto::WireMessage for $ty {
            const NAME: &'static str = stringify!($ty);
            $(const MAX_BYTES: usize = $max;)?
            fn proto(&self) -> u32 {
                self.proto
            }
        })+

        /// This module's wire messages with their JSON Schemas ([`crate::proto::schemas`]).
        pub(super) fn wire_schemas(out: &mut Vec<(String, serde_json::Value)>) {
            $(out.push((stringify!($ty).to_string(), $crate::proto::schemas::schema_of::<$ty>()));)+
        }
    };
}

mod api;
mod bundle;
mod cell;
mod keys;
mod learning;
mod recording;
mod report;
mod samples;
pub mod schemas;
mod seal;

pub use api::*;
pub use bundle::*;
pub use cell::*;
pub use keys::*;
pub use learning::*;
pub use recording::*;
pub use report::*;
pub use samples::*;
pub use seal::*;

/// Encodes a message in its wire form (JSON for all but [`LearningStats`]).
pub fn encode<M: WireMessage>(message: &M) -> Vec<u8> {
    message.to_wire()
}

/// Decodes and validates a message; the error says what was wrong.
pub fn decode<M: WireMessage>(bytes: &[u8]) -> Result<M, ProtoError> {
    if bytes.len() > M::MAX_BYTES {
        return Err(ProtoError::TooLarge { message: M::NAME, size: bytes.len(), limit: M::MAX_BYTES });
    }
    let message = M::from_wire(bytes)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_refuse_wildcards_and_reserved_prefix() {
        for bad in ["", "*", "a/b", "_coord", "a$b", &"x".repeat(65)] {
            assert!(validate_id("plant", bad).is_err(), "{bad:?} accepted");
        }
        assert!(validate_id("plant", "plant-1.north_A").is_ok());
    }
}
