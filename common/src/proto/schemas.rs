//! JSON Schemas of the wire for clients in other languages, generated from the message types (`schemars`),
//! so they cannot drift from what the code sends. Shipped in docs/schemas/ (one `<Name>.json` per
//! message, draft 2020-12); `SWAB_WRITE_SCHEMAS=1 cargo test -p swab-common --test it wire_schemas`
//! rewrites them, and the same test without the variable fails when the shipped files differ.
//!
//! Every type listed in a module's `wire_messages!` is here (the macro lists it); so are the coordinator
//! API's replies, which travel as [`ApiReply`] around a body. [`LearningStats`] is binary: its schema is the
//! one of its JSON header (docs/protocols.md gives the layout around it).

use schemars::JsonSchema;
use serde_json::Value;

use super::{
    api, bundle, cell, recording, report, samples, ApiReply, BundleCommandReply, DispatchRoundReply,
    FleetStatus, LearningStats, ResultsReply, RetryReply, RoundCommandReply, RoundData, SampleCommandReply,
    SitesReply, TaskLocation,
};

/// A type's schema as a standalone document (nested types under `$defs`).
pub fn schema_of<T: JsonSchema>() -> Value {
    schemars::generate::SchemaSettings::draft2020_12().into_generator().into_root_schema_for::<T>().to_value()
}

/// Every message of the wire, by name (the file name in docs/schemas without `.json`), with its schema.
pub fn wire_schemas() -> Vec<(String, Value)> {
    let mut out: Vec<(String, Value)> = Vec::new();
    api::wire_schemas(&mut out);
    bundle::wire_schemas(&mut out);
    cell::wire_schemas(&mut out);
    recording::wire_schemas(&mut out);
    report::wire_schemas(&mut out);
    samples::wire_schemas(&mut out);
    out.push(("LearningStats".into(), schema_of::<LearningStats>()));
    macro_rules! replies {
        ($($body:ident),+ $(,)?) => {
            $(out.push((concat!("ApiReply.", stringify!($body)).into(), schema_of::<ApiReply<$body>>()));)+
        };
    }
    replies!(
        DispatchRoundReply,
        RetryReply,
        RoundCommandReply,
        FleetStatus,
        ResultsReply,
        BundleCommandReply,
        RoundData,
        TaskLocation,
        SampleCommandReply,
        SitesReply,
    );
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The file text of a schema in docs/schemas: pretty JSON and a final newline.
pub fn schema_file_text(schema: &Value) -> String {
    let mut s = serde_json::to_string_pretty(schema).unwrap_or_default();
    s.push('\n');
    s
}
