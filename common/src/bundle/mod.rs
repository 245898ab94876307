//! Signed envelopes for Koopman model bundles.
//!
//! A [`SignedBundle`] is a [`Manifest`] (tool type, version, validity, key id, SHA-256 of the payload), the
//! payload as its exact canonical JSON text, and an ed25519 signature over the manifest. The payload text is
//! carried verbatim (a JSON string field) so that its digest never depends on a re-serialisation of floats.
//! The envelope is generic over the payload type through [`BundlePayload`], whose `validate` hook checks
//! dimensions, finiteness and closed-loop stability; its concrete model-set type is fixed elsewhere.
//!
//! Key files (see [`parse_signing_key`], [`parse_verifying_key`]): the 32-byte ed25519 secret seed or public
//! key as 64 hexadecimal characters; surrounding whitespace and `#` comment lines are ignored. PEM is not
//! accepted: hex keeps the agent free of an ASN.1 parser and the files diffable.

use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The envelope format this build reads and writes.
pub const BUNDLE_FORMAT: u32 = 1;
/// Domain separation: a signature over a bundle manifest can be mistaken for nothing else.
const SIGNING_CONTEXT: &[u8] = b"swabfleet-bundle-manifest-v1\n";

/// Why a bundle or a key was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BundleError {
    #[error("bundle is unsigned")]
    Unsigned,
    #[error("bad signature: {0}")]
    BadSignature(String),
    #[error("signed by key {found}, the pinned key is {pinned}")]
    WrongKey { found: String, pinned: String },
    #[error("payload digest mismatch: manifest says {manifest}, payload hashes to {actual}")]
    DigestMismatch { manifest: String, actual: String },
    #[error("stale bundle: version {version} is not newer than the current version {current}")]
    Stale { version: u64, current: u64 },
    #[error("bundle targets tool type {found:?}, this cell uses {expected:?}")]
    WrongToolType { found: String, expected: String },
    #[error("bundle expired at {expires_unix_s} (now {now_unix_s})")]
    Expired { expires_unix_s: i64, now_unix_s: i64 },
    #[error("bundle not valid before {created_unix_s} (now {now_unix_s})")]
    NotYetValid { created_unix_s: i64, now_unix_s: i64 },
    #[error("payload type {found:?}, expected {expected:?}")]
    WrongPayloadType { found: String, expected: String },
    #[error("payload invalid: {0}")]
    PayloadInvalid(String),
    #[error("unsupported envelope format {found} (this build reads {expected})")]
    Format { found: u32, expected: u32 },
    #[error("malformed envelope: {0}")]
    Malformed(String),
    #[error("bad key: {0}")]
    BadKey(String),
}

/// A payload an envelope can carry.
pub trait BundlePayload: Serialize + DeserializeOwned {
    /// Identifies the payload's schema in the manifest, e.g. `"koopman-model-set/1"`.
    const PAYLOAD_TYPE: &'static str;
    /// Dimensions, finiteness, closed-loop stability: the reason when the payload must not be run.
    fn validate(&self) -> Result<(), String>;
}

/// What the signature covers.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: u32,
    pub tool_type: String,
    pub version: u64,
    pub payload_type: String,
    pub created_unix_s: i64,
    pub expires_unix_s: i64,
    /// [`key_id`] of the signing key.
    pub key_id: String,
    /// Lower-case hex SHA-256 of the payload text's UTF-8 bytes.
    pub payload_sha256: String,
}

impl Manifest {
    fn signed_bytes(&self) -> Vec<u8> {
        // Field order is fixed by the struct and values are strings and integers: the JSON is canonical.
        let mut bytes = SIGNING_CONTEXT.to_vec();
        bytes.extend(serde_json::to_vec(self).unwrap_or_default());
        bytes
    }
}

/// The signed envelope as stored and shipped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignedBundle {
    pub manifest: Manifest,
    /// The canonical JSON text of the payload, verbatim.
    pub payload: String,
    /// Hex ed25519 signature over the manifest; `None` when unsigned.
    pub signature: Option<String>,
}

/// What a bundle is issued for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BundleSpec {
    pub tool_type: String,
    pub version: u64,
    pub created_unix_s: i64,
    pub expires_unix_s: i64,
}

/// A bundle whose envelope and payload checked out.
#[derive(Debug, Clone, PartialEq)]
pub struct VerifiedBundle<P> {
    pub manifest: Manifest,
    pub payload: P,
}

/// Short identifier of a public key: hex of the first 8 bytes of its SHA-256.
pub fn key_id(key: &VerifyingKey) -> String {
    hex::encode(&Sha256::digest(key.as_bytes())[..8])
}

/// Lower-case hex SHA-256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

impl SignedBundle {
    /// Serialises `payload` canonically and builds an unsigned envelope (see [`SignedBundle::sign`]).
    pub fn unsigned<P: BundlePayload>(
        payload: &P,
        spec: &BundleSpec,
        key_id: &str,
    ) -> Result<Self, BundleError> {
        payload.validate().map_err(BundleError::PayloadInvalid)?;
        let text = serde_json::to_string(payload).map_err(|e| BundleError::Malformed(e.to_string()))?;
        Ok(Self::from_payload_text(text, P::PAYLOAD_TYPE, spec, key_id))
    }

    /// An unsigned envelope around payload text already canonical (re-issuing a stored payload).
    pub fn from_payload_text(text: String, payload_type: &str, spec: &BundleSpec, key_id: &str) -> Self {
        let manifest = Manifest {
            format: BUNDLE_FORMAT,
            tool_type: spec.tool_type.clone(),
            version: spec.version,
            payload_type: payload_type.to_string(),
            created_unix_s: spec.created_unix_s,
            expires_unix_s: spec.expires_unix_s,
            key_id: key_id.to_string(),
            payload_sha256: sha256_hex(text.as_bytes()),
        };
        SignedBundle { manifest, payload: text, signature: None }
    }

    /// Validates, serialises and signs a payload.
    pub fn create<P: BundlePayload>(
        payload: &P,
        spec: &BundleSpec,
        key: &SigningKey,
    ) -> Result<Self, BundleError> {
        let mut bundle = Self::unsigned(payload, spec, &key_id(&key.verifying_key()))?;
        bundle.sign(key);
        Ok(bundle)
    }

    /// Signs the manifest (setting its key id to `key`'s).
    pub fn sign(&mut self, key: &SigningKey) {
        self.manifest.key_id = key_id(&key.verifying_key());
        let signature = key.sign(&self.manifest.signed_bytes());
        self.signature = Some(hex::encode(signature.to_bytes()));
    }

    /// Format, signature (presence, pinned key, validity) and payload digest: what a store can check without
    /// knowing the payload type.
    pub fn check_signature(&self, pinned: &VerifyingKey) -> Result<(), BundleError> {
        let m = &self.manifest;
        if m.format != BUNDLE_FORMAT {
            return Err(BundleError::Format { found: m.format, expected: BUNDLE_FORMAT });
        }
        let signature_hex = match &self.signature {
            Some(s) if !s.is_empty() => s,
            _ => return Err(BundleError::Unsigned),
        };
        let pinned_id = key_id(pinned);
        if m.key_id != pinned_id {
            return Err(BundleError::WrongKey { found: m.key_id.clone(), pinned: pinned_id });
        }
        let raw =
            hex::decode(signature_hex).map_err(|e| BundleError::BadSignature(format!("not hex: {e}")))?;
        let raw: [u8; 64] = raw
            .try_into()
            .map_err(|v: Vec<u8>| BundleError::BadSignature(format!("{} bytes, expected 64", v.len())))?;
        pinned
            .verify_strict(&m.signed_bytes(), &Signature::from_bytes(&raw))
            .map_err(|e| BundleError::BadSignature(e.to_string()))?;
        let actual = sha256_hex(self.payload.as_bytes());
        if actual != m.payload_sha256 {
            return Err(BundleError::DigestMismatch { manifest: m.payload_sha256.clone(), actual });
        }
        Ok(())
    }

    /// Checks everything an agent must check before it may switch the bundle in.
    ///
    /// Order: format, signature (presence, key, validity), digest, target tool type, version (must be newer
    /// than `current_version`; an equal version is refused too, as a different bundle cannot reuse a
    /// version), validity window, payload type, payload parse, payload validation.
    pub fn verify<P: BundlePayload>(
        &self,
        pinned: &VerifyingKey,
        current_version: Option<u64>,
        tool_type: &str,
        now_unix_s: i64,
    ) -> Result<VerifiedBundle<P>, BundleError> {
        self.check_signature(pinned)?;
        let m = &self.manifest;
        if m.tool_type != tool_type {
            return Err(BundleError::WrongToolType {
                found: m.tool_type.clone(),
                expected: tool_type.to_string(),
            });
        }
        if let Some(current) = current_version {
            if m.version <= current {
                return Err(BundleError::Stale { version: m.version, current });
            }
        }
        if now_unix_s >= m.expires_unix_s {
            return Err(BundleError::Expired { expires_unix_s: m.expires_unix_s, now_unix_s });
        }
        if now_unix_s < m.created_unix_s {
            return Err(BundleError::NotYetValid { created_unix_s: m.created_unix_s, now_unix_s });
        }
        if m.payload_type != P::PAYLOAD_TYPE {
            return Err(BundleError::WrongPayloadType {
                found: m.payload_type.clone(),
                expected: P::PAYLOAD_TYPE.into(),
            });
        }
        let payload: P = serde_json::from_str(&self.payload)
            .map_err(|e| BundleError::PayloadInvalid(format!("does not parse: {e}")))?;
        payload.validate().map_err(BundleError::PayloadInvalid)?;
        Ok(VerifiedBundle { manifest: m.clone(), payload })
    }

    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_default()
    }

    pub fn from_json(bytes: &[u8]) -> Result<Self, BundleError> {
        serde_json::from_slice(bytes).map_err(|e| BundleError::Malformed(e.to_string()))
    }
}

fn key_hex(text: &str) -> Result<[u8; 32], BundleError> {
    let hex_text: String = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect::<Vec<_>>()
        .concat();
    let raw = hex::decode(&hex_text).map_err(|e| BundleError::BadKey(format!("not hex: {e}")))?;
    raw.try_into().map_err(|v: Vec<u8>| BundleError::BadKey(format!("{} bytes, expected 32", v.len())))
}

/// Parses a signing-key file's text: the 32-byte secret seed in hex.
pub fn parse_signing_key(text: &str) -> Result<SigningKey, BundleError> {
    Ok(SigningKey::from_bytes(&key_hex(text)?))
}

/// Parses a public-key file's text: the 32-byte ed25519 public key in hex.
pub fn parse_verifying_key(text: &str) -> Result<VerifyingKey, BundleError> {
    VerifyingKey::from_bytes(&key_hex(text)?)
        .map_err(|e| BundleError::BadKey(format!("not a curve point: {e}")))
}

/// The text of a signing-key file for `key` (inverse of [`parse_signing_key`]).
pub fn signing_key_file_text(key: &SigningKey) -> String {
    format!("# swabfleet ed25519 signing key (secret seed, hex)\n{}\n", hex::encode(key.to_bytes()))
}

/// The text of a public-key file for `key` (inverse of [`parse_verifying_key`]).
pub fn verifying_key_file_text(key: &VerifyingKey) -> String {
    format!("# swabfleet ed25519 public key (hex), key id {}\n{}\n", key_id(key), hex::encode(key.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2x2 closed-loop matrix: valid when finite and Schur stable.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    struct Closed {
        a: Vec<Vec<f64>>,
    }

    impl BundlePayload for Closed {
        const PAYLOAD_TYPE: &'static str = "test-closed-loop/1";
        fn validate(&self) -> Result<(), String> {
            if self.a.len() != 2 || self.a.iter().any(|r| r.len() != 2) {
                return Err("a must be 2x2".into());
            }
            if self.a.iter().flatten().any(|v| !v.is_finite()) {
                return Err("a has a non-finite entry".into());
            }
            // Eigenvalues of a 2x2 from trace and determinant.
            let (t, d) =
                (self.a[0][0] + self.a[1][1], self.a[0][0] * self.a[1][1] - self.a[0][1] * self.a[1][0]);
            let disc = t * t / 4.0 - d;
            let rho = if disc >= 0.0 { (t / 2.0).abs() + disc.sqrt() } else { d.sqrt() };
            if rho >= 1.0 {
                return Err(format!("closed loop unstable: spectral radius {rho:.3}"));
            }
            Ok(())
        }
    }

    fn key(seed: u8) -> SigningKey {
        SigningKey::from_bytes(&[seed; 32])
    }

    fn spec(version: u64) -> BundleSpec {
        BundleSpec { tool_type: "sponge-a".into(), version, created_unix_s: 1_000, expires_unix_s: 2_000 }
    }

    fn stable() -> Closed {
        Closed { a: vec![vec![0.5, 0.1], vec![0.0, 0.9]] }
    }

    #[test]
    fn round_trip_through_json_verifies() {
        let k = key(7);
        let b = SignedBundle::create(&stable(), &spec(3), &k).unwrap();
        let back = SignedBundle::from_json(&b.to_json()).unwrap();
        let v: VerifiedBundle<Closed> = back.verify(&k.verifying_key(), Some(2), "sponge-a", 1_500).unwrap();
        assert_eq!(v.payload, stable());
        assert_eq!(v.manifest.version, 3);
        assert_eq!(v.manifest.key_id, key_id(&k.verifying_key()));
    }

    #[test]
    fn every_failure_has_its_error() {
        let k = key(7);
        let pinned = k.verifying_key();
        let good = SignedBundle::create(&stable(), &spec(3), &k).unwrap();
        let check = |b: &SignedBundle, cur: Option<u64>, tool: &str, now: i64| {
            b.verify::<Closed>(&pinned, cur, tool, now)
        };

        let mut unsigned = good.clone();
        unsigned.signature = None;
        assert_eq!(check(&unsigned, None, "sponge-a", 1_500), Err(BundleError::Unsigned));

        let other = SignedBundle::create(&stable(), &spec(3), &key(8)).unwrap();
        assert!(matches!(check(&other, None, "sponge-a", 1_500), Err(BundleError::WrongKey { .. })));

        // A forged signature under the pinned key id.
        let mut forged = other.clone();
        forged.manifest.key_id = key_id(&pinned);
        assert!(matches!(check(&forged, None, "sponge-a", 1_500), Err(BundleError::BadSignature(_))));

        // Tampering with a signed manifest field breaks the signature.
        let mut bumped = good.clone();
        bumped.manifest.version = 99;
        assert!(matches!(check(&bumped, None, "sponge-a", 1_500), Err(BundleError::BadSignature(_))));

        // Tampering with the payload breaks the digest.
        let mut tampered = good.clone();
        tampered.payload = tampered.payload.replace("0.9", "0.8");
        assert!(matches!(check(&tampered, None, "sponge-a", 1_500), Err(BundleError::DigestMismatch { .. })));

        assert_eq!(
            check(&good, Some(3), "sponge-a", 1_500),
            Err(BundleError::Stale { version: 3, current: 3 })
        );
        assert_eq!(
            check(&good, Some(5), "sponge-a", 1_500),
            Err(BundleError::Stale { version: 3, current: 5 })
        );
        assert!(matches!(check(&good, None, "brush-b", 1_500), Err(BundleError::WrongToolType { .. })));
        assert_eq!(
            check(&good, None, "sponge-a", 2_000),
            Err(BundleError::Expired { expires_unix_s: 2_000, now_unix_s: 2_000 })
        );
        assert!(matches!(check(&good, None, "sponge-a", 999), Err(BundleError::NotYetValid { .. })));

        // An unstable payload signed anyway (bypassing `create`'s check) is refused on verify.
        let unstable = Closed { a: vec![vec![1.2, 0.0], vec![0.0, 0.5]] };
        let text = serde_json::to_string(&unstable).unwrap();
        let mut bad = SignedBundle::from_payload_text(text, Closed::PAYLOAD_TYPE, &spec(4), "");
        bad.sign(&k);
        match check(&bad, None, "sponge-a", 1_500) {
            Err(BundleError::PayloadInvalid(why)) => assert!(why.contains("spectral radius 1.200"), "{why}"),
            other => panic!("unstable payload not refused: {other:?}"),
        }
        assert!(matches!(SignedBundle::create(&unstable, &spec(4), &k), Err(BundleError::PayloadInvalid(_))));

        assert!(matches!(SignedBundle::from_json(b"{\"manifest\":1}"), Err(BundleError::Malformed(_))));
    }

    #[test]
    fn key_files_round_trip_and_refuse_garbage() {
        let k = key(3);
        let parsed = parse_signing_key(&signing_key_file_text(&k)).unwrap();
        assert_eq!(parsed.to_bytes(), k.to_bytes());
        let pubk = parse_verifying_key(&verifying_key_file_text(&k.verifying_key())).unwrap();
        assert_eq!(pubk, k.verifying_key());
        assert!(matches!(parse_signing_key("abcd"), Err(BundleError::BadKey(m)) if m.contains("2 bytes")));
        assert!(matches!(parse_verifying_key("zz"), Err(BundleError::BadKey(_))));
    }
}
