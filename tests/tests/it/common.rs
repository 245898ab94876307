//! Setup the deployment test modules share: the workspace root and a test PKI from deploy/dev-ca.sh.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root (deploy/ and its scripts live there).
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("workspace root").to_path_buf()
}

/// Makes a development PKI in `<dir>/pki` with deploy/dev-ca.sh (needs openssl) for the given
/// `plant:cell`s, and returns that folder.
pub fn dev_ca(dir: &Path, cells: &[&str]) -> PathBuf {
    let pki = dir.join("pki");
    let status = Command::new("bash")
        .arg(repo().join("deploy/dev-ca.sh"))
        .arg(&pki)
        .args(cells)
        .status()
        .expect("run dev-ca.sh");
    assert!(status.success(), "dev-ca.sh failed: {status}");
    pki
}
