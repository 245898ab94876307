//! Key files: a fresh ed25519 pair written as the binaries read it (hex secret seed, mode 0600, never
//! overwriting; hex public key beside it with extension `.pub`).

use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use ed25519_dalek::SigningKey;
use swab_common::bundle::{key_id, signing_key_file_text, verifying_key_file_text};

/// Writes a new key pair: the secret key at `out` (created, mode 0600; an existing file is an error) and
/// the public key at `out` with extension `.pub`. Returns the public key's path and its key id.
pub fn write_key_pair(out: &Path) -> std::io::Result<(PathBuf, String)> {
    let key = SigningKey::from_bytes(&rand::random::<[u8; 32]>());
    let public = out.with_extension("pub");
    if public == out {
        return Err(std::io::Error::other(format!(
            "{}: the secret key file must not end in .pub",
            out.display()
        )));
    }
    let mut f =
        std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(out).map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!("creating {} (an existing key is never overwritten): {e}", out.display()),
            )
        })?;
    f.write_all(signing_key_file_text(&key).as_bytes())?;
    f.sync_all()?;
    std::fs::write(&public, verifying_key_file_text(&key.verifying_key()))?;
    Ok((public, key_id(&key.verifying_key())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;
    use swab_common::bundle::{parse_signing_key, parse_verifying_key};

    #[test]
    fn a_pair_reads_back_is_private_and_is_never_overwritten() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("cell.key");
        let (public, id) = write_key_pair(&out).unwrap();
        let secret = parse_signing_key(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let public_key = parse_verifying_key(&std::fs::read_to_string(&public).unwrap()).unwrap();
        assert_eq!(secret.verifying_key(), public_key);
        assert_eq!(id, key_id(&public_key));
        assert_eq!(std::fs::metadata(&out).unwrap().permissions().mode() & 0o777, 0o600);
        assert!(write_key_pair(&out).is_err(), "an existing key was overwritten");
        assert_eq!(
            parse_signing_key(&std::fs::read_to_string(&out).unwrap()).unwrap().to_bytes(),
            secret.to_bytes()
        );
    }
}
