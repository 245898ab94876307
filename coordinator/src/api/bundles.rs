//! `bundles`: list, publish (signature checked against the publish key), promote, roll back (re-signed
//! with the coordinator's key). A promote or rollback announces the new current bundle.

use swab_common::bundle::SignedBundle;
use swab_common::proto::{self, BundleCommand, BundleCommandReply, BundleCommandRequest};

use crate::core::{listing, lock, now_ms, Core};
use crate::{learning, CoordError};

pub(super) async fn handle(
    core: &Core,
    session: &zenoh::Session,
    r: BundleCommandRequest,
) -> Result<BundleCommandReply, CoordError> {
    let (reply, announce) = command(core, r.command)?;
    if let Some(tool) = announce {
        core.announce_current(session, &tool).await;
    }
    Ok(reply)
}

/// Runs the command; returns the bundles after it and the tool type whose current bundle changed.
fn command(core: &Core, cmd: BundleCommand) -> Result<(BundleCommandReply, Option<String>), CoordError> {
    let mut announce = None;
    {
        let mut store = lock(&core.store);
        match cmd {
            BundleCommand::List => {}
            BundleCommand::Publish { envelope } => {
                let bytes = serde_json::to_vec(&envelope).unwrap_or_default();
                let b = SignedBundle::from_json(&bytes)?;
                proto::validate_id("tool_type", &b.manifest.tool_type)?;
                if let Some(k) = &core.cfg.publish_key {
                    b.check_signature(k)
                        .map_err(|e| CoordError::Request(format!("refused to publish: {e}")))?;
                }
                store.add_bundle(&listing(&b), &b.to_json())?;
            }
            BundleCommand::Promote { tool_type, version } => {
                store.promote(&tool_type, version, now_ms())?;
                announce = Some(tool_type);
            }
            BundleCommand::Rollback { tool_type } => {
                let key = core.cfg.signing_key.as_ref().ok_or_else(|| {
                    CoordError::Request("rollback needs the coordinator's signing key (--signing-key)".into())
                })?;
                let current = store.current_bundle(&tool_type)?.map(|b| b.listing.version);
                let history = store.promotion_history(&tool_type)?;
                let Some(&previous) = history.iter().find(|v| Some(**v) != current) else {
                    return Err(CoordError::Request(format!(
                        "{tool_type} has no earlier promoted bundle to roll back to"
                    )));
                };
                learning::reissue(&mut store, key, &tool_type, previous, now_ms())?;
                announce = Some(tool_type);
            }
        }
    }
    let bundles = lock(&core.store).bundles()?.into_iter().map(|r| r.listing).collect();
    Ok((BundleCommandReply { bundles }, announce))
}
