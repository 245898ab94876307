//! Model bundles as files: signing a model set (`swab-coordinator bundles sign`) and the checks an envelope
//! must pass before an operator publishes it (`swabctl bundles publish`).
//!
//! Both reuse [`SignedBundle`]: signing is [`SignedBundle::create`] (as the demo signs), the pre-publish check
//! is [`SignedBundle::verify`] — what an agent runs before it switches a bundle in — plus the one thing an
//! agent cannot see from its own settings: that the manifest's tool type is the one the models were
//! identified for.

use ed25519_dalek::{SigningKey, VerifyingKey};
use swab_common::bundle::{BundleError, BundleSpec, SignedBundle, VerifiedBundle};
use swab_common::models::CellModelSet;

/// Longest validity `bundles sign` issues, days: a bundle outliving a year of sponge batches is a mistake.
pub const MAX_VALID_DAYS: u32 = 366;

/// What `bundles sign` is asked to issue.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SignOptions {
    /// The tool type the bundle targets; the models' own when `None` (and it must match them when given).
    pub tool_type: Option<String>,
    /// The bundle version (at least 1; the store and the agents refuse a version that is not newer).
    pub version: u64,
    /// Valid from `now_unix_s` for this many days (1..=[`MAX_VALID_DAYS`]).
    pub valid_days: u32,
    pub now_unix_s: i64,
}

/// Parses `models_json` (what `swab-agent identify` writes), checks it and signs it with `key`.
pub fn sign_models(
    models_json: &str,
    key: &SigningKey,
    opts: &SignOptions,
) -> Result<SignedBundle, BundleError> {
    let models: CellModelSet = serde_json::from_str(models_json)
        .map_err(|e| BundleError::PayloadInvalid(format!("the model set does not parse: {e}")))?;
    if opts.version == 0 {
        return Err(BundleError::Malformed("version must be at least 1".into()));
    }
    if !(1..=MAX_VALID_DAYS).contains(&opts.valid_days) {
        return Err(BundleError::Malformed(format!(
            "validity of {} days is outside 1..={MAX_VALID_DAYS}",
            opts.valid_days
        )));
    }
    let tool_type = opts.tool_type.clone().unwrap_or_else(|| models.tool_type.clone());
    if tool_type != models.tool_type {
        return Err(BundleError::WrongToolType { found: models.tool_type.clone(), expected: tool_type });
    }
    swab_common::proto::validate_id("tool_type", &tool_type)
        .map_err(|e| BundleError::Malformed(e.to_string()))?;
    let spec = BundleSpec {
        tool_type,
        version: opts.version,
        created_unix_s: opts.now_unix_s,
        expires_unix_s: opts.now_unix_s + i64::from(opts.valid_days) * 24 * 3600,
    };
    SignedBundle::create(&models, &spec, key)
}

/// The checks before publishing: everything an agent checks ([`SignedBundle::verify`]: format, signature by
/// `pinned`, digest, validity window, payload type, the models' dimensions and closed-loop stability), and
/// that the manifest's tool type is the models' own.
pub fn check_before_publish(
    bundle: &SignedBundle,
    pinned: &VerifyingKey,
    now_unix_s: i64,
) -> Result<VerifiedBundle<CellModelSet>, BundleError> {
    let tool = bundle.manifest.tool_type.clone();
    let verified = bundle.verify::<CellModelSet>(pinned, None, &tool, now_unix_s)?;
    if verified.payload.tool_type != tool {
        return Err(BundleError::WrongToolType { found: verified.payload.tool_type.clone(), expected: tool });
    }
    Ok(verified)
}

#[cfg(test)]
mod tests {
    use super::*;
    use swab_common::region_stats::testing::{set_with, A_TRUE, B_TRUE};

    fn key(b: u8) -> SigningKey {
        SigningKey::from_bytes(&[b; 32])
    }

    fn opts() -> SignOptions {
        SignOptions { tool_type: None, version: 3, valid_days: 30, now_unix_s: 1_800_000_000 }
    }

    fn models_json() -> (CellModelSet, String) {
        let set = set_with(A_TRUE, B_TRUE);
        let text = serde_json::to_string(&set).unwrap();
        (set, text)
    }

    #[test]
    fn a_signed_model_set_passes_the_publish_checks_with_what_was_asked() {
        let (set, text) = models_json();
        let b = sign_models(&text, &key(1), &opts()).expect("signed");
        assert_eq!(b.manifest.tool_type, set.tool_type);
        assert_eq!(b.manifest.version, 3);
        assert_eq!(b.manifest.expires_unix_s - b.manifest.created_unix_s, 30 * 24 * 3600);
        let v = check_before_publish(&b, &key(1).verifying_key(), 1_800_000_100).expect("checks pass");
        assert_eq!(v.payload, set);
    }

    #[test]
    fn bad_input_is_refused_naming_what_is_wrong() {
        let (_, text) = models_json();
        let err = sign_models("{\"tool_type\": 1}", &key(1), &opts()).unwrap_err();
        assert!(matches!(&err, BundleError::PayloadInvalid(m) if m.contains("does not parse")), "{err}");
        let err = sign_models(&text, &key(1), &SignOptions { version: 0, ..opts() }).unwrap_err();
        assert!(err.to_string().contains("version must be at least 1"), "{err}");
        for days in [0, MAX_VALID_DAYS + 1] {
            let err = sign_models(&text, &key(1), &SignOptions { valid_days: days, ..opts() }).unwrap_err();
            assert!(err.to_string().contains("days is outside"), "{err}");
        }
        let other = SignOptions { tool_type: Some("mop-9".into()), ..opts() };
        let err = sign_models(&text, &key(1), &other).unwrap_err();
        assert!(matches!(&err, BundleError::WrongToolType { expected, .. } if expected == "mop-9"), "{err}");
        // An unstable model set is not signed: the payload's own validation runs first.
        let mut unstable = set_with(A_TRUE, B_TRUE);
        unstable.regions[0].a.data[0] = 5.0;
        let unstable = serde_json::to_string(&unstable).unwrap();
        let err = sign_models(&unstable, &key(1), &opts()).unwrap_err();
        assert!(matches!(err, BundleError::PayloadInvalid(_)), "{err}");
    }

    #[test]
    fn publish_checks_refuse_a_foreign_key_an_expired_bundle_and_a_relabelled_tool() {
        let (_, text) = models_json();
        let b = sign_models(&text, &key(1), &opts()).unwrap();
        let err = check_before_publish(&b, &key(2).verifying_key(), 1_800_000_100).unwrap_err();
        assert!(matches!(err, BundleError::WrongKey { .. }), "{err}");
        let late = 1_800_000_000 + 31 * 24 * 3600;
        let err = check_before_publish(&b, &key(1).verifying_key(), late).unwrap_err();
        assert!(matches!(err, BundleError::Expired { .. }), "{err}");
        // A manifest re-labelled for another tool and re-signed: the signature holds, the models disagree.
        let mut relabelled = b.clone();
        relabelled.manifest.tool_type = "mop-9".into();
        relabelled.sign(&key(1));
        let err = check_before_publish(&relabelled, &key(1).verifying_key(), 1_800_000_100).unwrap_err();
        assert!(matches!(&err, BundleError::WrongToolType { expected, .. } if expected == "mop-9"), "{err}");
    }
}
