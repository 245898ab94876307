//! Router configurations generated from an inventory of plants and cells: one `zenohd` config per plant
//! router and one for the enterprise router, each with mutual TLS and an access-control list that names
//! every client by its certificate's common name (as `deploy/dev-ca.sh` issues them). Nobody edits an ACL
//! by hand: a cell is added to the inventory and the configs are rendered again
//! (`swab-coordinator deploy routers --inventory FILE --out DIR`).
//!
//! What the lists allow (zenoh 1.x `access_control`, deny by default):
//! - on a plant router: the coordinator and the enterprise router everything under `swab/**`; the operator
//!   (`swabctl`) queries of the coordinator's API and of recordings, and watching; each cell puts, replies,
//!   queryables and its liveliness token only under its own `swab/<plant>/<cell>/**`, plus subscribing to
//!   and querying the bundle announcements, the current bundle and reconciliation. A cell may never put on
//!   or serve `swab/_bundles/**`, `swab/_coord/**` or another cell's keys.
//! - on the enterprise router: the coordinator everything; the operator as above; each plant router
//!   (`router:plant:<plant>`) only its own plant's cell channels (`swab/<plant>/*/<channel>`), the shared
//!   bundle and reconciliation subscriptions and queries, and never a bundle or API put or reply — a
//!   compromised plant cannot forge fleet bundles, nor speak for another plant's cells.

use std::collections::BTreeSet;
use std::path::Path;

use serde::Deserialize;
use serde_json::{json, Value};
use swab_common::proto::{self, Channel};

/// The plants and cells of a deployment, as `deploy/inventory.toml` lists them.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inventory {
    /// Folder holding the PKI on every host (`ca.pem`, each router's `.pem`/`.key`).
    #[serde(default = "default_tls_dir")]
    pub tls_dir: String,
    /// The enterprise router that links the plants; absent for a single plant running on its own.
    #[serde(default)]
    pub enterprise: Option<Enterprise>,
    /// Every plant with its cells.
    pub plants: Vec<Plant>,
}

/// Where the plant routers reach the enterprise router.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Enterprise {
    /// Host name the plant routers connect to (it must be in the enterprise certificate's names).
    #[serde(default = "default_enterprise_host")]
    pub host: String,
    #[serde(default = "default_port")]
    pub port: u16,
}

/// One plant: its id and its cells' ids.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plant {
    pub id: String,
    /// Port its router listens on.
    #[serde(default = "default_port")]
    pub port: u16,
    pub cells: Vec<String>,
}

fn default_tls_dir() -> String {
    "/etc/swabfleet/tls".into()
}
fn default_enterprise_host() -> String {
    "enterprise-router".into()
}
fn default_port() -> u16 {
    7447
}

/// What is wrong with an inventory.
#[derive(Debug, thiserror::Error)]
pub enum InventoryError {
    #[error("{path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("inventory: {0}")]
    Invalid(String),
}

impl Inventory {
    /// Reads and checks an inventory file.
    pub fn load(path: &Path) -> Result<Self, InventoryError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|source| InventoryError::Read { path: shown.clone(), source })?;
        Self::parse(&text).map_err(|e| match e {
            InventoryError::Parse { message, .. } => InventoryError::Parse { path: shown, message },
            other => other,
        })
    }

    /// Parses and checks inventory text: ids as the wire allows them, no plant or cell listed twice, at
    /// least one cell per plant, and an enterprise router whenever there are several plants.
    pub fn parse(text: &str) -> Result<Self, InventoryError> {
        let inv: Inventory = toml::from_str(text)
            .map_err(|e| InventoryError::Parse { path: "inventory".into(), message: e.to_string() })?;
        if inv.plants.is_empty() {
            return Err(InventoryError::Invalid("no plants: list at least one [[plants]]".into()));
        }
        let mut plants = BTreeSet::new();
        for p in &inv.plants {
            proto::validate_id("plant", &p.id)
                .map_err(|e| InventoryError::Invalid(format!("plant {:?}: {e}", p.id)))?;
            if !plants.insert(p.id.as_str()) {
                return Err(InventoryError::Invalid(format!("plant {:?} is listed twice", p.id)));
            }
            if p.cells.is_empty() {
                return Err(InventoryError::Invalid(format!("plant {:?} has no cells", p.id)));
            }
            let mut cells = BTreeSet::new();
            for c in &p.cells {
                proto::validate_id("cell", c)
                    .map_err(|e| InventoryError::Invalid(format!("plant {:?}, cell {c:?}: {e}", p.id)))?;
                if !cells.insert(c.as_str()) {
                    return Err(InventoryError::Invalid(format!(
                        "plant {:?}: cell {c:?} is listed twice",
                        p.id
                    )));
                }
            }
        }
        if inv.plants.len() > 1 && inv.enterprise.is_none() {
            return Err(InventoryError::Invalid(format!(
                "{} plants but no [enterprise] router to link them",
                inv.plants.len()
            )));
        }
        if inv.tls_dir.is_empty() || inv.tls_dir.contains('"') {
            return Err(InventoryError::Invalid(format!("tls_dir {:?} is not a usable folder", inv.tls_dir)));
        }
        Ok(inv)
    }
}

/// The certificate common names the ACLs match (`deploy/dev-ca.sh` issues exactly these).
pub mod names {
    pub const COORDINATOR: &str = "coordinator";
    pub const OPERATOR: &str = "operator";
    pub const ENTERPRISE_ROUTER: &str = "router:enterprise";
    /// A plant router's common name.
    pub fn plant_router(plant: &str) -> String {
        format!("router:plant:{plant}")
    }
    /// A cell's common name.
    pub fn cell(plant: &str, cell: &str) -> String {
        format!("cell:{plant}:{cell}")
    }
    /// A plant router's certificate and config file stem.
    pub fn plant_router_file(plant: &str) -> String {
        format!("plant-router-{plant}")
    }
}

const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
];
const OWN_KEYS_MESSAGES: [&str; 6] =
    ["put", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token"];

fn rule(id: &str, messages: &[&str], flows: &[&str], permission: &str, keys: &[String]) -> Value {
    json!({ "id": id, "messages": messages, "flows": flows, "permission": permission, "key_exprs": keys })
}

fn subject(id: &str, cn: &str) -> Value {
    json!({ "id": id, "cert_common_names": [cn] })
}

fn policy(id: &str, rules: &[&str], subjects: &[String]) -> Value {
    json!({ "id": id, "rules": rules, "subjects": subjects })
}

fn keys(list: &[&str]) -> Vec<String> {
    list.iter().map(|k| k.to_string()).collect()
}

/// The rules both routers share: trusted subjects, the operator, and the shared bundle/reconcile keys.
fn common_rules() -> Vec<Value> {
    let all = keys(&["swab/**"]);
    vec![
        rule("trusted-all", &ALL_MESSAGES, &["egress", "ingress"], "allow", &all),
        rule(
            "operator-ingress",
            &["query"],
            &["ingress"],
            "allow",
            &keys(&["swab/_coord/**", "swab/*/*/recordings/*"]),
        ),
        rule(
            "watch-ingress",
            &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            &["ingress"],
            "allow",
            &all,
        ),
        rule("delivery-egress", &ALL_MESSAGES, &["egress"], "allow", &all),
        rule(
            "shared-ingress",
            &["declare_subscriber", "query"],
            &["ingress"],
            "allow",
            &keys(&["swab/_bundles/*/announce", "swab/_bundles/*/current", "swab/_coord/reconcile"]),
        ),
    ]
}

/// An access-control list that denies whatever its rules do not allow.
fn acl(rules: Vec<Value>, subjects: Vec<Value>, policies: Vec<Value>) -> Value {
    json!({ "enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies })
}

fn tls(inv: &Inventory, stem: &str) -> Value {
    let p = |f: String| format!("{}/{f}", inv.tls_dir.trim_end_matches('/'));
    json!({
        "root_ca_certificate": p("ca.pem".into()),
        "listen_certificate": p(format!("{stem}.pem")),
        "listen_private_key": p(format!("{stem}.key")),
        "connect_certificate": p(format!("{stem}.pem")),
        "connect_private_key": p(format!("{stem}.key")),
        "enable_mtls": true,
        "verify_name_on_connect": true,
    })
}

fn router(listen_port: u16, connect: Vec<String>, tls: Value, acl: Value) -> Value {
    json!({
        "mode": "router",
        "listen": { "endpoints": [format!("tls/0.0.0.0:{listen_port}")] },
        "connect": { "endpoints": connect },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "adminspace": { "enabled": false },
        "transport": { "link": { "tls": tls } },
        "access_control": acl,
    })
}

/// The plant router's config for `plant`.
pub fn plant_router(inv: &Inventory, plant: &Plant) -> Value {
    let mut rules = common_rules();
    // The cells: the shared subscriptions and queries, what they receive, then each cell's own keys.
    rules.push(rule(
        "cell-shared-egress",
        &["put", "reply", "declare_subscriber", "declare_queryable"],
        &["egress"],
        "allow",
        &keys(&["swab/_bundles/**", "swab/_coord/reconcile"]),
    ));
    // swabctl's recording queries may name any cell (swab/*/*/recordings/<task>); they reach every cell, which
    // answers only for its own keys (the only ones it may reply on).
    rules.push(rule(
        "cell-recordings-egress",
        &["query"],
        &["egress"],
        "allow",
        &keys(&["swab/*/*/recordings/*"]),
    ));
    let mut subjects = vec![
        subject("coordinator", names::COORDINATOR),
        subject("enterprise-router", names::ENTERPRISE_ROUTER),
        subject("operator", names::OPERATOR),
    ];
    let mut policies = vec![
        policy("coordinator", &["trusted-all"], &["coordinator".into(), "enterprise-router".into()]),
        policy("operator", &["operator-ingress", "watch-ingress", "delivery-egress"], &["operator".into()]),
    ];
    let cell_ids: Vec<String> = plant.cells.iter().map(|c| format!("{}-{c}", plant.id)).collect();
    policies.push(policy(
        "cells",
        &["shared-ingress", "cell-shared-egress", "cell-recordings-egress"],
        &cell_ids,
    ));
    for (cell, id) in plant.cells.iter().zip(&cell_ids) {
        let rule_id = format!("cell-{id}");
        rules.push(rule(
            &rule_id,
            &OWN_KEYS_MESSAGES,
            &["egress", "ingress"],
            "allow",
            &[format!("{}/{}/{cell}/**", proto::ROOT, plant.id)],
        ));
        subjects.push(subject(id, &names::cell(&plant.id, cell)));
        policies.push(policy(id, &[&rule_id], std::slice::from_ref(id)));
    }
    let connect =
        inv.enterprise.as_ref().map(|e| vec![format!("tls/{}:{}", e.host, e.port)]).unwrap_or_default();
    let acl = acl(rules, subjects, policies);
    router(plant.port, connect, tls(inv, &names::plant_router_file(&plant.id)), acl)
}

/// The enterprise router's config, or `None` when the inventory has no enterprise router.
pub fn enterprise_router(inv: &Inventory) -> Option<Value> {
    let e = inv.enterprise.as_ref()?;
    let mut rules = common_rules();
    // Bundles and the API must never come from a plant, whatever the allow rules say.
    rules.push(rule(
        "no-bundles-from-plants",
        &["put", "delete", "reply", "declare_queryable"],
        &["ingress"],
        "deny",
        &keys(&["swab/_bundles/**", "swab/_coord/**"]),
    ));
    let mut subjects = vec![subject("coordinator", names::COORDINATOR), subject("operator", names::OPERATOR)];
    let mut policies = vec![
        policy("coordinator", &["trusted-all"], &["coordinator".into()]),
        policy("operator", &["operator-ingress", "watch-ingress", "delivery-egress"], &["operator".into()]),
    ];
    for plant in &inv.plants {
        // Cell channels of this plant only: plant and cell ids never start with '_', bundle and API keys do.
        let mut plant_keys: Vec<String> =
            Channel::ALL.iter().map(|c| format!("{}/{}/*/{}", proto::ROOT, plant.id, c.suffix())).collect();
        plant_keys.push(format!("{}/{}/*/recordings/*", proto::ROOT, plant.id));
        let rule_id = format!("plant-traffic-{}", plant.id);
        rules.push(rule(&rule_id, &OWN_KEYS_MESSAGES, &["ingress"], "allow", &plant_keys));
        let subject_id = format!("plant-router-{}", plant.id);
        subjects.push(subject(&subject_id, &names::plant_router(&plant.id)));
        policies.push(policy(
            &format!("plant-{}", plant.id),
            &[&rule_id, "shared-ingress", "delivery-egress", "no-bundles-from-plants"],
            &[subject_id],
        ));
    }
    let acl = acl(rules, subjects, policies);
    Some(router(e.port, Vec::new(), tls(inv, "enterprise-router"), acl))
}

fn header(what: &str, inv: &Inventory) -> String {
    let plants: Vec<String> =
        inv.plants.iter().map(|p| format!("{} ({})", p.id, p.cells.join(", "))).collect();
    format!(
        "// {what}\n\
         // Generated by `swab-coordinator deploy routers` from the inventory: edit the inventory and render\n\
         // again, never this file. Plants: {}.\n\
         // Mutual TLS on every link; the ACL (deny by default) names each client by its certificate's common\n\
         // name as deploy/dev-ca.sh issues them: coordinator, operator, router:enterprise,\n\
         // router:plant:<plant>, cell:<plant>:<cell>. What each may do: coordinator/src/deploy.rs.\n",
        plants.join("; ")
    )
}

/// Every router config the inventory calls for, as (file name, text): `plant-router-<plant>.json5` per plant
/// and `enterprise-router.json5` when there is an enterprise router. JSON is valid JSON5; zenohd reads it.
pub fn render(inv: &Inventory) -> Vec<(String, String)> {
    let text = |v: &Value| serde_json::to_string_pretty(v).expect("a JSON value serialises") + "\n";
    let mut out = Vec::new();
    for plant in &inv.plants {
        let what = format!(
            "zenohd for plant {}: its cells (and a coordinator in the plant) are its clients.",
            plant.id
        );
        out.push((
            format!("{}.json5", names::plant_router_file(&plant.id)),
            header(&what, inv) + &text(&plant_router(inv, plant)),
        ));
    }
    if let Some(e) = enterprise_router(inv) {
        let what = "zenohd linking the plants: the plant routers, the coordinator and swabctl connect here.";
        out.push(("enterprise-router.json5".into(), header(what, inv) + &text(&e)));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO: &str = r#"
        [enterprise]
        [[plants]]
        id = "plant-a"
        cells = ["cell-1", "cell-2"]
        [[plants]]
        id = "plant-b"
        cells = ["cell-1"]
    "#;

    fn rule_keys(cfg: &Value, id: &str) -> Vec<String> {
        let r = cfg["access_control"]["rules"].as_array().unwrap().iter().find(|r| r["id"] == id).unwrap();
        r["key_exprs"].as_array().unwrap().iter().map(|k| k.as_str().unwrap().to_string()).collect()
    }

    #[test]
    fn each_cell_gets_a_subject_and_a_rule_for_its_own_keys_only() {
        let inv = Inventory::parse(TWO).unwrap();
        let a = plant_router(&inv, &inv.plants[0]);
        assert_eq!(rule_keys(&a, "cell-plant-a-cell-2"), vec!["swab/plant-a/cell-2/**"]);
        let subjects = a["access_control"]["subjects"].to_string();
        assert!(subjects.contains("cell:plant-a:cell-1") && subjects.contains("cell:plant-a:cell-2"));
        assert!(!subjects.contains("plant-b"), "plant-a's router knows only its own cells: {subjects}");
        assert_eq!(a["connect"]["endpoints"][0], "tls/enterprise-router:7447");
        assert_eq!(
            a["transport"]["link"]["tls"]["listen_certificate"],
            "/etc/swabfleet/tls/plant-router-plant-a.pem"
        );
    }

    #[test]
    fn a_plant_router_may_carry_only_its_own_plants_cell_channels() {
        let inv = Inventory::parse(TWO).unwrap();
        let e = enterprise_router(&inv).unwrap();
        let b = rule_keys(&e, "plant-traffic-plant-b");
        assert!(b.iter().all(|k| k.starts_with("swab/plant-b/*/")), "{b:?}");
        for c in Channel::ALL {
            assert!(b.contains(&format!("swab/plant-b/*/{}", c.suffix())), "{c:?} missing from {b:?}");
        }
        assert!(e["access_control"]["subjects"].to_string().contains("router:plant:plant-b"));
    }

    #[test]
    fn bad_inventories_are_refused_naming_what_is_wrong() {
        let e = Inventory::parse("[[plants]]\nid = \"p\"\ncels = [\"c\"]\n").unwrap_err().to_string();
        assert!(e.contains("cels"), "{e}");
        let e = Inventory::parse("[[plants]]\nid = \"p\"\ncells = [\"c\", \"c\"]\n").unwrap_err().to_string();
        assert!(e.contains("\"c\" is listed twice"), "{e}");
        let e = Inventory::parse("[[plants]]\nid = \"_p\"\ncells = [\"c\"]\n").unwrap_err().to_string();
        assert!(e.contains("\"_p\""), "{e}");
        let e = Inventory::parse(
            "[[plants]]\nid = \"p\"\ncells = [\"c\"]\n[[plants]]\nid = \"q\"\ncells = [\"c\"]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("no [enterprise]"), "{e}");
        let e = Inventory::parse("[[plants]]\nid = \"p\"\ncells = []\n").unwrap_err().to_string();
        assert!(e.contains("no cells"), "{e}");
    }

    /// The configs shipped in deploy/zenohd/ are exactly what the shipped inventory renders.
    #[test]
    fn the_shipped_router_configs_are_the_shipped_inventory_rendered() {
        let deploy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy");
        let inv = Inventory::load(&deploy.join("inventory.toml")).unwrap();
        for (name, text) in render(&inv) {
            let shipped = std::fs::read_to_string(deploy.join("zenohd").join(&name))
                .unwrap_or_else(|e| panic!("deploy/zenohd/{name}: {e}"));
            assert!(
                shipped == text,
                "deploy/zenohd/{name} differs from the inventory: run \
                 `swab-coordinator deploy routers --inventory deploy/inventory.toml --out deploy/zenohd`"
            );
        }
    }
}
