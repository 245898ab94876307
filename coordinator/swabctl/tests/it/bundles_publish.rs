//! `swabctl bundles publish` refuses, before sending anything, an envelope the agents would refuse: a
//! tampered payload, a key file that is not the signer's or no key at all, a file that is no envelope; each
//! exits 1 with a message naming the file and the check that failed. An envelope that passes the checks
//! gets as far as asking the coordinator (here none answers: exit 1 for that, and a different message).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use ed25519_dalek::SigningKey;
use swab_common::bundle::verifying_key_file_text;
use swab_common::region_stats::testing::{set_with, A_TRUE, B_TRUE};
use swab_coordinator::bundle_file::{sign_models, SignOptions};

const BIN: &str = env!("CARGO_BIN_EXE_swabctl");
const REFUSED: &str = "refused, nothing published";

/// `swabctl --config <empty file> --timeout-ms 300 bundles publish FILE --key KEY`, on a Zenoh session
/// with no endpoint (multicast scouting is off by default) and none of the test's `SWAB__*` variables.
fn publish(dir: &Path, file: &Path, key: &Path) -> Output {
    let settings = dir.join("swabctl.toml");
    std::fs::write(&settings, "").unwrap();
    Command::new(BIN)
        .env_clear()
        .arg("--config")
        .arg(&settings)
        .args(["--timeout-ms", "300", "bundles", "publish"])
        .arg(file)
        .arg("--key")
        .arg(key)
        .output()
        .expect("swabctl runs")
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn refused(out: &Output, needles: &[&str]) {
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{e}");
    for n in needles {
        assert!(e.contains(n), "{n:?} not in: {e}");
    }
    assert!(out.stdout.is_empty(), "nothing published: {}", String::from_utf8_lossy(&out.stdout));
}

#[test]
fn an_envelope_the_agents_would_refuse_is_not_published_and_exits_1_naming_the_check() {
    let dir = tempfile::tempdir().unwrap();
    let signer = SigningKey::from_bytes(&[5; 32]);
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() as i64;
    let models = serde_json::to_string(&set_with(A_TRUE, B_TRUE)).unwrap();
    let opts = SignOptions { tool_type: None, version: 2, valid_days: 30, now_unix_s: now - 10 };
    let bundle = sign_models(&models, &signer, &opts).unwrap();
    let good = dir.path().join("bundle.json");
    std::fs::write(&good, bundle.to_json()).unwrap();
    let key = write(dir.path(), "bundle-signing.pub", &verifying_key_file_text(&signer.verifying_key()));

    // The models edited after signing: the payload no longer hashes to the signed digest.
    let mut envelope: serde_json::Value = serde_json::from_slice(&bundle.to_json()).unwrap();
    let payload = envelope["payload"].as_str().unwrap().to_string();
    assert!(payload.contains("0.9"), "the fixture's A holds 0.9: {payload}");
    envelope["payload"] = payload.replacen("0.9", "0.7", 1).into();
    let tampered = write(dir.path(), "tampered.json", &envelope.to_string());
    refused(&publish(dir.path(), &tampered, &key), &["tampered.json", REFUSED, "payload digest mismatch"]);

    // Another key than the signer's: the envelope's key and the pinned one are named.
    let other = SigningKey::from_bytes(&[6; 32]).verifying_key();
    let wrong = write(dir.path(), "other.pub", &verifying_key_file_text(&other));
    refused(&publish(dir.path(), &good, &wrong), &["bundle.json", REFUSED, "the pinned key is"]);
    // A key file that is no key, and one that is not there.
    let junk_key = write(dir.path(), "junk.pub", "abcd\n");
    refused(&publish(dir.path(), &good, &junk_key), &["the key file", "junk.pub", "bad key"]);
    refused(&publish(dir.path(), &good, &dir.path().join("nowhere.pub")), &["reading", "nowhere.pub"]);
    // A file that is no envelope (the model set itself, say).
    let not_envelope = write(dir.path(), "models.json", &models);
    refused(&publish(dir.path(), &not_envelope, &key), &["models.json is not a bundle envelope"]);

    // The untouched envelope passes every check and is sent: only the coordinator's silence fails it.
    let out = publish(dir.path(), &good, &key);
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(!e.contains(REFUSED), "the checks passed: {e}");
    assert!(e.contains("no coordinator answered on swab/_coord/bundles"), "{e}");
}
