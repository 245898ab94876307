//! docs/schemas/ is what the types generate: one file per wire message, no file left over. With
//! `SWAB_WRITE_SCHEMAS=1` the test rewrites the folder instead (after a change to a message type).
//! Messages built here validate against their schema and a broken one does not; the messages a running
//! fleet emits are validated in swabctl's `wire` test.

use std::collections::BTreeSet;
use std::path::PathBuf;

use swab_common::proto::schemas::{schema_file_text, wire_schemas};
use swab_common::proto::{self, AgentStatus, CellState, PROTO_VERSION};

fn dir() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/schemas"))
}

#[test]
fn wire_schemas_shipped_in_docs_are_the_generated_ones() {
    let schemas = wire_schemas();
    let names: BTreeSet<&str> = schemas.iter().map(|(n, _)| n.as_str()).collect();
    for must in ["AgentStatus", "TelemetrySample"] {
        assert!(names.contains(must), "no schema for {must}: {names:?}");
    }
    let dir = dir();
    if std::env::var("SWAB_WRITE_SCHEMAS").as_deref() == Ok("1") {
        std::fs::create_dir_all(&dir).unwrap();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "json") {
                std::fs::remove_file(p).unwrap();
            }
        }
        for (name, schema) in &schemas {
            std::fs::write(dir.join(format!("{name}.json")), schema_file_text(schema)).unwrap();
        }
    }
    let mut stale = Vec::new();
    for (name, schema) in &schemas {
        let path = dir.join(format!("{name}.json"));
        match std::fs::read_to_string(&path) {
            Ok(text) if text == schema_file_text(schema) => {}
            Ok(_) => stale.push(format!("{name}.json differs")),
            Err(e) => stale.push(format!("{name}.json: {e}")),
        }
    }
    let wanted: BTreeSet<String> = schemas.iter().map(|(n, _)| format!("{n}.json")).collect();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        if name.ends_with(".json") && !wanted.contains(&name) {
            stale.push(format!("{name} is no message's"));
        }
    }
    assert!(
        stale.is_empty(),
        "docs/schemas is out of date ({}); regenerate with \
         SWAB_WRITE_SCHEMAS=1 cargo test -p swab-common --test it wire_schemas",
        stale.join("; ")
    );
}

#[test]
fn a_status_validates_against_its_shipped_schema_and_a_broken_one_does_not() {
    let schema: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir().join("AgentStatus.json")).unwrap()).unwrap();
    let v = jsonschema::validator_for(&schema).expect("the schema compiles");
    let status = AgentStatus {
        proto: PROTO_VERSION,
        plant: "p1".into(),
        cell: "c1".into(),
        tool_type: "sponge-std".into(),
        sites: vec!["s1".into()],
        state: CellState::Idle,
        queue_len: 0,
        queue_capacity: 8,
        outbox_len: 0,
        bundle: None,
        bundle_refusal: None,
        seq: 3,
        at_ms: 1_700_000_000_000,
    };
    let good: serde_json::Value = serde_json::from_slice(&proto::encode(&status)).unwrap();
    if let Err(e) = v.validate(&good) {
        panic!("{e}: {good}");
    }
    let mut bad = good.clone();
    bad["queue_len"] = (-1).into();
    assert!(!v.is_valid(&bad), "a negative queue length");
    let mut bad = good;
    bad.as_object_mut().unwrap().remove("plant");
    assert!(!v.is_valid(&bad), "no plant");
}
