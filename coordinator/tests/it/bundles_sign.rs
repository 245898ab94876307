//! `swab-coordinator bundles sign` as an operator runs it: a good model set gives an envelope the agents'
//! checks accept (exit 0); a missing or bad signing key, models that are not a stable model set, an existing
//! output and a bad command line exit non-zero with a message naming what is wrong, and write nothing.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use ed25519_dalek::SigningKey;
use swab_common::bundle::{signing_key_file_text, SignedBundle};
use swab_common::region_stats::testing::{set_with, A_TRUE, B_TRUE};
use swab_coordinator::bundle_file::check_before_publish;

const BIN: &str = env!("CARGO_BIN_EXE_swab-coordinator");

/// `swab-coordinator --config <empty file> [--signing-key KEY] bundles sign ARGS`, with no `SWAB__*`
/// variable of the test's environment.
fn sign(dir: &Path, key: Option<&Path>, args: &[&str]) -> Output {
    let settings = dir.join("swab-coordinator.toml");
    std::fs::write(&settings, "").unwrap();
    let mut cmd = Command::new(BIN);
    cmd.env_clear().arg("--config").arg(&settings);
    if let Some(key) = key {
        cmd.arg("--signing-key").arg(key);
    }
    cmd.args(["bundles", "sign"]).args(args).output().expect("swab-coordinator runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_model_set_is_signed_into_an_envelope_the_agents_checks_accept() {
    let dir = tempfile::tempdir().unwrap();
    let signer = SigningKey::from_bytes(&[5; 32]);
    let key = write(dir.path(), "bundle-signing.key", &signing_key_file_text(&signer));
    let set = set_with(A_TRUE, B_TRUE);
    let models = write(dir.path(), "models.json", &serde_json::to_string_pretty(&set).unwrap());
    let out_file = dir.path().join("bundle.json");
    let out = sign(
        dir.path(),
        Some(&key),
        &["--models", path(&models), "--out", path(&out_file), "--version", "4", "--valid-days", "7"],
    );
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains(&format!("{} v4 signed by key", set.tool_type)) && stdout.contains("(7 days)"),
        "{stdout}"
    );
    let bundle = SignedBundle::from_json(&std::fs::read(&out_file).unwrap()).unwrap();
    let now = bundle.manifest.created_unix_s + 1;
    let verified =
        check_before_publish(&bundle, &signer.verifying_key(), now).expect("the agents' checks pass");
    assert_eq!(verified.payload, set);
    assert_eq!(bundle.manifest.expires_unix_s - bundle.manifest.created_unix_s, 7 * 24 * 3600);

    // The envelope exists now: a second run does not overwrite it.
    let again = sign(
        dir.path(),
        Some(&key),
        &["--models", path(&models), "--out", path(&out_file), "--version", "5"],
    );
    assert_eq!(again.status.code(), Some(1), "{}", stderr(&again));
    assert!(stderr(&again).contains("an existing file is not overwritten"), "{}", stderr(&again));
    assert_eq!(SignedBundle::from_json(&std::fs::read(&out_file).unwrap()).unwrap().manifest.version, 4);
}

#[test]
fn a_bad_key_bad_models_or_a_bad_command_line_exit_non_zero_naming_what_is_wrong_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let key =
        write(dir.path(), "bundle-signing.key", &signing_key_file_text(&SigningKey::from_bytes(&[5; 32])));
    let set = set_with(A_TRUE, B_TRUE);
    let models = write(dir.path(), "models.json", &serde_json::to_string(&set).unwrap());
    let out_file = dir.path().join("bundle.json");
    let args = |m: &Path| {
        vec![
            "--models".to_string(),
            path(m).into(),
            "--out".into(),
            path(&out_file).into(),
            "--version".into(),
            "1".into(),
        ]
    };
    let run = |key: Option<&Path>, m: &Path| {
        let a = args(m);
        sign(dir.path(), key, &a.iter().map(String::as_str).collect::<Vec<_>>())
    };

    // No signing key configured.
    let out = run(None, &models);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains("no signing key: set coordinator.signing_key (or --signing-key)"),
        "{}",
        stderr(&out)
    );
    // A key file that is no key: the setting, the flag it came from and the file are named.
    let not_a_key = write(dir.path(), "not-a.key", "abcd\n");
    let out = run(Some(&not_a_key), &models);
    let e = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(
        e.contains("coordinator.signing_key") && e.contains("--signing-key") && e.contains("not-a.key"),
        "{e}"
    );
    // A key file that is not there.
    let out = run(Some(&dir.path().join("missing.key")), &models);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("missing.key"), "{}", stderr(&out));

    // Models edited into an unstable set (the open loop's A scaled up): refused before signing.
    let mut unstable = set.clone();
    unstable.regions[0].a.data[0] = 5.0;
    let tampered = write(dir.path(), "tampered.json", &serde_json::to_string(&unstable).unwrap());
    let out = run(Some(&key), &tampered);
    let e = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(e.contains("signing") && e.contains("tampered.json") && e.contains("payload invalid"), "{e}");
    // Not a model set at all.
    let junk = write(dir.path(), "junk.json", "{\"tool_type\": 1}");
    let out = run(Some(&key), &junk);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains("junk.json") && stderr(&out).contains("does not parse"),
        "{}",
        stderr(&out)
    );
    // A models file that is not there.
    let out = run(Some(&key), &dir.path().join("nowhere.json"));
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("reading") && stderr(&out).contains("nowhere.json"), "{}", stderr(&out));
    // Version 0 and a validity past a year.
    let out = sign(
        dir.path(),
        Some(&key),
        &["--models", path(&models), "--out", path(&out_file), "--version", "0"],
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("version must be at least 1"), "{}", stderr(&out));
    let out = sign(
        dir.path(),
        Some(&key),
        &["--models", path(&models), "--out", path(&out_file), "--version", "1", "--valid-days", "400"],
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("days is outside"), "{}", stderr(&out));
    assert!(!out_file.exists(), "nothing written by a refused run");

    // A bad command line is exit 2: clap's usage error, naming the flag.
    let out = sign(dir.path(), Some(&key), &["--models", path(&models), "--out", path(&out_file)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--version"), "{}", stderr(&out));
    let out = sign(
        dir.path(),
        Some(&key),
        &["--models", path(&models), "--out", path(&out_file), "--version", "-3"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(!out_file.exists());
}
