//! The shipped example settings (deploy/config/*.toml) load with the binaries' loaders, and their TLS
//! sections give zenoh configs that zenoh accepts, pointing at certificates deploy/dev-ca.sh made.
//! Needs openssl (the script's one tool); no router.

use std::path::{Path, PathBuf};
use swab_host::settings::BinarySettings;

use swab_agent::settings::{Hardware, Settings as AgentSettings};
use swab_coordinator::settings::{Settings as CoordSettings, SwabctlSettings};
use swab_host::settings::{Origin, SettingsError};

use crate::common::{dev_ca, repo};

fn pki() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    let pki = dev_ca(dir.path(), &["plant-a:cell-1"]);
    (dir, pki)
}

fn tls_env(pki: &Path, who: &str) -> Vec<(String, String)> {
    let p = |n: String| pki.join(n).display().to_string();
    vec![
        ("SWAB__ZENOH__TLS__ROOT_CA".into(), p("ca.pem".into())),
        ("SWAB__ZENOH__TLS__CERT".into(), p(format!("{who}.pem"))),
        ("SWAB__ZENOH__TLS__KEY".into(), p(format!("{who}.key"))),
    ]
}

fn json(c: &zenoh::Config, path: &str) -> String {
    c.get_json(path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

#[test]
fn the_example_agent_settings_load_and_give_a_tls_zenoh_config() {
    let (_d, pki) = pki();
    let file = repo().join("deploy/config/swab-agent.toml");
    let mut env = tls_env(&pki, "cell-plant-a-cell-1");
    env.push(("SWAB__AGENT__PINNED_KEY".into(), pki.join("bundle-signing.pub").display().to_string()));
    let identity = pki.join("cell-plant-a-cell-1.identity.key").display().to_string();
    env.push(("SWAB__AGENT__IDENTITY_KEY".into(), identity));
    env.push(("SWAB__SAFETY__MAX_FORCE_N".into(), "20".into()));
    // The example names the cell's FSR characterisation (required on a real cell): one here.
    let fsr = pki.join("fsr-calibration.csv");
    std::fs::write(&fsr, "adc,newtons\n0,0\n1200,2\n2600,8\n4095,25\n").unwrap();
    env.push(("SWAB__HARDWARE__FSR_CALIBRATION".into(), fsr.display().to_string()));
    let s = AgentSettings::load_from(Some(&file), env.clone()).expect("the example loads");

    // default < file < environment, on the real schema.
    assert_eq!(s.values().safety.max_force_n, 20.0);
    assert_eq!(s.origin("safety.max_force_n"), Origin::Env { var: "SWAB__SAFETY__MAX_FORCE_N".into() });
    assert_eq!(s.values().agent.plant, "plant-a");
    assert_eq!(s.origin("agent.plant"), Origin::File { path: file.clone() });
    assert_eq!(s.values().hardware.sim_config, None);
    assert_eq!(s.origin("hardware.sim_config"), Origin::Default);

    let cfg = s.agent_config().expect("agent config");
    assert_eq!(
        (cfg.plant.as_str(), cfg.cell.as_str(), cfg.tool_type.as_str()),
        ("plant-a", "cell-1", "sponge-std")
    );
    assert_eq!(cfg.sites, vec!["line1-conveyor".to_string(), "line1-slicer".into()]);
    match s.hardware().expect("hardware") {
        Hardware::Rtde { arm, fsr, pad } => {
            assert_eq!(arm.addr.to_string(), "192.0.2.10:30004");
            assert_eq!((fsr.path.as_str(), pad.path.as_str()), ("/dev/ttyACM0", "/dev/ttyACM1"));
        }
        other => panic!("the example drives a UR over RTDE, got {other:?}"),
    }

    let z = s.zenoh_config().expect("zenoh accepts the TLS config");
    assert_eq!(json(&z, "mode"), "\"client\"");
    assert_eq!(json(&z, "connect/endpoints"), "[\"tls/plant-router:7447\"]");
    assert_eq!(json(&z, "scouting/multicast/enabled"), "false");
    assert_eq!(json(&z, "transport/link/tls/enable_mtls"), "true");
    let ca = pki.join("ca.pem").display().to_string();
    assert_eq!(json(&z, "transport/link/tls/root_ca_certificate"), format!("{ca:?}"));
    let cert = format!("{:?}", pki.join("cell-plant-a-cell-1.pem").display().to_string());
    assert_eq!(json(&z, "transport/link/tls/connect_certificate"), cert);
    assert_eq!(json(&z, "transport/link/tls/listen_certificate"), cert);

    let rendered = s.check().expect("config check passes");
    assert!(
        rendered.contains(&format!("# FSR curve in use: {}", fsr.display()))
            && rendered.contains("hardware.fsr_calibration from environment variable"),
        "{rendered}"
    );
    // Without the file, a real cell has no FSR curve: refused, naming the setting.
    let no_fsr: Vec<_> = env.into_iter().filter(|(k, _)| k != "SWAB__HARDWARE__FSR_CALIBRATION").collect();
    let text = std::fs::read_to_string(&file).unwrap();
    let stripped = pki.join("agent-without-fsr.toml");
    std::fs::write(
        &stripped,
        text.lines().filter(|l| !l.starts_with("fsr_calibration")).collect::<Vec<_>>().join("\n"),
    )
    .unwrap();
    let e = AgentSettings::load_from(Some(&stripped), no_fsr).unwrap_err();
    assert_eq!(e.key(), Some("hardware.fsr_calibration"), "{e}");
    assert!(
        rendered.contains("safety.max_force_n = 20.0") && rendered.contains("SWAB__SAFETY__MAX_FORCE_N"),
        "{rendered}"
    );
}

#[test]
fn the_example_coordinator_and_swabctl_settings_load() {
    let (_d, pki) = pki();
    let mut env = tls_env(&pki, "coordinator");
    env.push(("SWAB__COORDINATOR__SIGNING_KEY".into(), pki.join("bundle-signing.key").display().to_string()));
    env.push(("SWAB__COORDINATOR__PUBLISH_KEY".into(), pki.join("bundle-signing.pub").display().to_string()));
    let s = CoordSettings::load_from(Some(&repo().join("deploy/config/swab-coordinator.toml")), env)
        .expect("the example loads");
    let c = s.coordinator_config().expect("the script's key pair parses");
    assert_eq!(
        c.signing_key.expect("signing key").verifying_key(),
        c.publish_key.expect("publish key"),
        "dev-ca.sh's bundle-signing.key and .pub are one ed25519 pair"
    );
    let l = s.learning();
    assert!(l.enabled);
    assert_eq!((l.refit_after_samples, l.canary_results, l.held_out_every), (100_000, 2, 4));
    let z = s.zenoh_config().expect("zenoh accepts it");
    assert_eq!(json(&z, "transport/link/tls/verify_name_on_connect"), "true");

    let ctl = SwabctlSettings::load_from(
        Some(&repo().join("deploy/config/swabctl.toml")),
        tls_env(&pki, "operator"),
    )
    .expect("swabctl example loads");
    assert_eq!(ctl.timeout(), std::time::Duration::from_secs(3));
    ctl.check().expect("swabctl config check");
}

#[test]
fn an_unknown_key_in_the_example_or_the_environment_is_refused_with_its_source() {
    let (d, pki) = pki();
    let text = std::fs::read_to_string(repo().join("deploy/config/swab-agent.toml")).unwrap();
    let bad = d.path().join("agent.toml");
    std::fs::write(&bad, text.replace("max_force_n = 25.0", "max_force = 25.0")).unwrap();
    let e = AgentSettings::load_from(Some(&bad), tls_env(&pki, "cell-plant-a-cell-1")).unwrap_err();
    assert!(
        matches!(&e, SettingsError::UnknownKey { key, origin: Origin::File { path }, .. }
            if key == "safety.max_force" && path == &bad),
        "{e}"
    );
    let mut env = tls_env(&pki, "cell-plant-a-cell-1");
    env.push(("SWAB__ZENOH__TLS__CA".into(), "x".into()));
    let e = AgentSettings::load_from(Some(&repo().join("deploy/config/swab-agent.toml")), env).unwrap_err();
    assert!(
        matches!(&e, SettingsError::UnknownKey { key, origin: Origin::Env { var }, .. }
            if key == "zenoh.tls.ca" && var == "SWAB__ZENOH__TLS__CA"),
        "{e}"
    );
}

#[test]
fn the_router_configs_parse_as_zenoh_configs_with_mtls_and_a_deny_by_default_acl() {
    let mut names: Vec<String> = std::fs::read_dir(repo().join("deploy/zenohd"))
        .expect("deploy/zenohd")
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".json5"))
        .collect();
    names.sort();
    assert!(names.len() >= 2, "a plant router and the enterprise router are shipped: {names:?}");
    for name in &names {
        let path = repo().join("deploy/zenohd").join(name);
        let c = zenoh::Config::from_file(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(json(&c, "mode"), "\"router\"", "{name}");
        assert_eq!(json(&c, "transport/link/tls/enable_mtls"), "true", "{name}");
        assert_eq!(json(&c, "scouting/multicast/enabled"), "false", "{name}");
        assert_eq!(json(&c, "access_control/enabled"), "true", "{name}");
        assert_eq!(json(&c, "access_control/default_permission"), "\"deny\"", "{name}");
        // Every policy names rules and subjects that exist.
        let acl: serde_json::Value = serde_json::from_str(&json(&c, "access_control")).unwrap();
        let ids = |k: &str| -> Vec<String> {
            acl[k].as_array().unwrap().iter().map(|r| r["id"].as_str().unwrap().to_string()).collect()
        };
        let (rules, subjects) = (ids("rules"), ids("subjects"));
        for p in acl["policies"].as_array().unwrap() {
            for r in p["rules"].as_array().unwrap() {
                assert!(rules.contains(&r.as_str().unwrap().to_string()), "{name}: policy names rule {r}");
            }
            for s in p["subjects"].as_array().unwrap() {
                assert!(
                    subjects.contains(&s.as_str().unwrap().to_string()),
                    "{name}: policy names subject {s}"
                );
            }
        }
        // No rule lets anyone but the trusted subjects put on bundle keys.
        for p in acl["policies"].as_array().unwrap() {
            let trusted = p["subjects"].as_array().unwrap().iter().all(|s| {
                let s = s.as_str().unwrap();
                s == "coordinator" || s == "enterprise-router"
            });
            if trusted {
                continue;
            }
            for r in p["rules"].as_array().unwrap() {
                let rule = acl["rules"].as_array().unwrap().iter().find(|x| x["id"] == *r).unwrap();
                let allows_put = rule["permission"] == "allow"
                    && rule["messages"].as_array().unwrap().iter().any(|m| m == "put")
                    && rule["flows"].as_array().unwrap().iter().any(|f| f == "ingress");
                let on_bundles = rule["key_exprs"].as_array().unwrap().iter().any(|k| {
                    let k = k.as_str().unwrap();
                    k.starts_with("swab/_bundles") || k == "swab/**"
                });
                assert!(!(allows_put && on_bundles), "{name}: rule {r} lets policy {} put bundles", p["id"]);
            }
        }
    }
}

/// Every `SWAB__…` variable an example names (in a comment or not) is a setting of the binary that reads
/// that file: a comment pointing at a variable the loader refuses would send an operator astray.
#[test]
fn every_variable_the_examples_name_is_a_setting_of_their_binary() {
    use swab_host::settings::env_vars;
    let known = [
        ("swab-agent.toml", env_vars::<swab_agent::settings::AgentSettings>()),
        ("swab-coordinator.toml", env_vars::<swab_coordinator::settings::CoordinatorSettings>()),
        ("swabctl.toml", env_vars::<swab_coordinator::settings::CtlSettings>()),
    ];
    let mut named = 0;
    for (file, vars) in &known {
        let text = std::fs::read_to_string(repo().join("deploy/config").join(file)).unwrap();
        for (i, _) in text.match_indices("SWAB__") {
            let var: String = text[i..]
                .chars()
                .take_while(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == '_')
                .collect();
            // The pattern itself (`SWAB__SECTION__KEY`) is not a variable.
            if var == "SWAB__SECTION__KEY" {
                continue;
            }
            assert!(vars.contains(&var), "{file} names {var}, which is not a setting of its binary");
            named += 1;
        }
    }
    assert!(named >= 2, "the examples name their override variables: {named} found");
}
