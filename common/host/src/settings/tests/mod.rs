//! The layering machinery on a small schema.

mod errors;

use super::*;
use serde::Deserialize;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Motor {
    max_speed: f64,
    name: String,
    ports: Vec<String>,
    calibration: Option<PathBuf>,
    enabled: bool,
}

impl Default for Motor {
    fn default() -> Self {
        Motor { max_speed: 1.5, name: "m0".into(), ports: vec!["a".into()], calibration: None, enabled: true }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Demo {
    motor: Motor,
    log: LogSettings,
}

fn file(text: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("demo.toml");
    std::fs::write(&p, text).unwrap();
    (dir, p)
}

fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
    pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
}

#[test]
fn defaults_then_file_then_environment() {
    let (_d, p) = file("[motor]\nmax_speed = 2.5\nname = \"from-file\"\n\n[log]\nlevel = \"debug\"\n");
    let l = Layered::<Demo>::load(Some(&p), env(&[("SWAB__MOTOR__NAME", "007"), ("OTHER", "x")])).unwrap();
    assert_eq!(l.values.motor.max_speed, 2.5, "file over default");
    assert_eq!(l.values.motor.name, "007", "environment over file; a number-like string stays a string");
    assert_eq!(l.values.motor.ports, vec!["a".to_string()], "default kept");
    assert_eq!(l.values.log.level, "debug");
    assert_eq!(l.origin("motor.max_speed"), Origin::File { path: p.clone() });
    assert_eq!(l.origin("motor.name"), Origin::Env { var: "SWAB__MOTOR__NAME".into() });
    assert_eq!(l.origin("motor.ports"), Origin::Default);
    let r = l.render();
    assert!(r.contains("motor.name = \"007\""), "{r}");
    assert!(r.contains("# environment variable SWAB__MOTOR__NAME"), "{r}");
    assert!(r.contains("motor.calibration = <unset>"), "{r}");
    assert!(r
        .lines()
        .any(|line| line.starts_with("motor.max_speed = 2.5") && line.contains(&p.display().to_string())));
}

#[test]
fn environment_lists_options_and_booleans_are_parsed() {
    let l = Layered::<Demo>::load(
        None,
        env(&[
            ("SWAB__MOTOR__PORTS", "tcp/a:1, tcp/b:2"),
            ("SWAB__MOTOR__CALIBRATION", "/etc/cal.json"),
            ("SWAB__MOTOR__ENABLED", "false"),
            ("SWAB__MOTOR__MAX_SPEED", "0.75"),
        ]),
    )
    .unwrap();
    assert_eq!(l.values.motor.ports, vec!["tcp/a:1".to_string(), "tcp/b:2".into()]);
    assert_eq!(l.values.motor.calibration, Some(PathBuf::from("/etc/cal.json")));
    assert!(!l.values.motor.enabled);
    assert_eq!(l.values.motor.max_speed, 0.75);
}

#[test]
fn unknown_keys_are_refused_naming_key_and_source() {
    let (_d, p) = file("[motor]\nmax_sped = 2.5\n");
    match Layered::<Demo>::load(Some(&p), Vec::new()) {
        Err(SettingsError::UnknownKey { key, origin, known, .. }) => {
            assert_eq!(key, "motor.max_sped");
            assert_eq!(origin, Origin::File { path: p.clone() });
            assert!(known.contains("motor.max_speed"), "{known}");
        }
        other => panic!("expected an unknown key, got {other:?}"),
    }
    let (_d2, p2) = file("[motr]\nmax_speed = 2.5\n");
    assert!(matches!(
        Layered::<Demo>::load(Some(&p2), Vec::new()),
        Err(SettingsError::UnknownKey { key, .. }) if key == "motr"
    ));
    match Layered::<Demo>::load(None, env(&[("SWAB__MOTOR__SPEED", "3")])) {
        Err(SettingsError::UnknownKey { key, origin, .. }) => {
            assert_eq!(key, "motor.speed");
            assert_eq!(origin, Origin::Env { var: "SWAB__MOTOR__SPEED".into() });
        }
        other => panic!("expected an unknown key, got {other:?}"),
    }
    // A section is not a value.
    assert!(matches!(
        Layered::<Demo>::load(None, env(&[("SWAB__MOTOR", "3")])),
        Err(SettingsError::UnknownKey { key, .. }) if key == "motor"
    ));
    let e = Layered::<Demo>::load(None, env(&[("SWAB__MOTOR__SPEED", "3")])).unwrap_err().to_string();
    assert!(e.contains("motor.speed") && e.contains("SWAB__MOTOR__SPEED"), "{e}");
}

#[test]
fn bad_values_are_refused_naming_key_and_source() {
    let (_d, p) = file("[motor]\nmax_speed = \"fast\"\n");
    match Layered::<Demo>::load(Some(&p), Vec::new()) {
        Err(SettingsError::BadValue { key, origin, detail }) => {
            assert_eq!(key, "motor.max_speed");
            assert_eq!(origin, Origin::File { path: p.clone() });
            assert!(detail.contains("fast"), "{detail}");
        }
        other => panic!("expected a bad value, got {other:?}"),
    }
    match Layered::<Demo>::load(None, env(&[("SWAB__MOTOR__ENABLED", "perhaps")])) {
        Err(SettingsError::BadValue { key, origin, .. }) => {
            assert_eq!(key, "motor.enabled");
            assert_eq!(origin, Origin::Env { var: "SWAB__MOTOR__ENABLED".into() });
        }
        other => panic!("expected a bad value, got {other:?}"),
    }
    match Layered::<Demo>::load(None, env(&[("SWAB__LOG__FORMAT", "fancy")])) {
        Err(SettingsError::BadValue { key, origin, detail }) => {
            assert_eq!(key, "log.format");
            assert_eq!(origin, Origin::Env { var: "SWAB__LOG__FORMAT".into() });
            assert!(detail.contains("fancy"), "{detail}");
        }
        other => panic!("expected a bad value, got {other:?}"),
    }
    let (_d3, p3) = file("[motor]\nmax_speed = [\n");
    assert!(
        matches!(Layered::<Demo>::load(Some(&p3), Vec::new()), Err(SettingsError::Parse { path, .. }) if path == p3)
    );
    let (_d4, p4) = file("motor = 3\n");
    assert!(matches!(
        Layered::<Demo>::load(Some(&p4), Vec::new()),
        Err(SettingsError::BadValue { key, .. }) if key == "motor"
    ));
}

#[test]
fn the_settings_file_is_explicit_or_the_system_one() {
    let dir = tempfile::tempdir().unwrap();
    assert_eq!(config_file_in(dir.path(), "swab-agent", None).unwrap(), None);
    let sys = dir.path().join("swab-agent.toml");
    std::fs::write(&sys, "").unwrap();
    assert_eq!(config_file_in(dir.path(), "swab-agent", None).unwrap(), Some(sys.clone()));
    let missing = dir.path().join("nope.toml");
    assert!(matches!(
        config_file_in(dir.path(), "swab-agent", Some(&missing)),
        Err(SettingsError::Read { path, .. }) if path == missing
    ));
    assert_eq!(env_var_for("zenoh.tls.root_ca"), "SWAB__ZENOH__TLS__ROOT_CA");
}

#[test]
fn command_line_flags_override_file_and_environment_and_are_named() {
    let (_d, p) = file("[motor]\nmax_speed = 2.5\nports = [\"f\"]\n");
    let l = Layered::<Demo>::load_with(
        Some(&p),
        env(&[("SWAB__MOTOR__MAX_SPEED", "3.0")]),
        vec![
            Override::text("motor.max_speed", "--speed", "4.5"),
            Override::list("motor.ports", "--port", vec!["x".into(), "y".into()]),
        ],
    )
    .unwrap();
    assert_eq!(l.values.motor.max_speed, 4.5, "flag over environment over file");
    assert_eq!(l.values.motor.ports, vec!["x".to_string(), "y".to_string()]);
    assert_eq!(l.origin("motor.max_speed"), Origin::Cli { flag: "--speed".into() });
    assert!(l.render().contains("# command-line flag --port"), "{}", l.render());
    match Layered::<Demo>::load_with(
        None,
        env(&[]),
        vec![Override::text("motor.max_speed", "--speed", "fast")],
    ) {
        Err(SettingsError::BadValue { key, origin, .. }) => {
            assert_eq!((key.as_str(), origin), ("motor.max_speed", Origin::Cli { flag: "--speed".into() }))
        }
        other => panic!("expected a bad value, got {other:?}"),
    }
    match Layered::<Demo>::load_with(None, env(&[]), vec![Override::text("motor.speed", "--speed", "1")]) {
        Err(SettingsError::UnknownKey { key, origin, .. }) => {
            assert_eq!((key.as_str(), origin), ("motor.speed", Origin::Cli { flag: "--speed".into() }))
        }
        other => panic!("expected an unknown key, got {other:?}"),
    }
    assert!(matches!(
        Layered::<Demo>::load_with(None, env(&[]), vec![Override::text("motor.ports", "--port", "a")]),
        Err(SettingsError::BadValue { .. })
    ));
}

/// Settings with a map keyed by the user (as the coordinator's `[sites]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct WithMap {
    motor: Motor,
    zones: BTreeMap<String, Vec<String>>,
}

#[test]
fn a_map_section_takes_the_users_keys_and_still_refuses_unknown_keys_elsewhere() {
    let (_d, p) = file("[zones]\nhall-a = [\"s1\", \"s2\"]\nhall-b = [\"s3\"]\n");
    let l = Layered::<WithMap>::load(Some(&p), env(&[])).unwrap();
    assert_eq!(l.values.zones.get("hall-a"), Some(&vec!["s1".to_string(), "s2".to_string()]));
    assert_eq!(l.values.zones.len(), 2);
    assert_eq!(l.origin("zones.hall-b"), Origin::File { path: p.clone() });
    let (_d, p) = file("[zones.hall-a]\nnested = 1\n");
    let e = Layered::<WithMap>::load(Some(&p), env(&[])).unwrap_err();
    assert!(matches!(&e, SettingsError::BadValue { key, .. } if key == "zones.hall-a"), "{e}");
    let (_d, p) = file("[motor]\nzones = 1\n");
    let e = Layered::<WithMap>::load(Some(&p), env(&[])).unwrap_err();
    assert!(matches!(&e, SettingsError::UnknownKey { key, .. } if key == "motor.zones"), "{e}");
}
