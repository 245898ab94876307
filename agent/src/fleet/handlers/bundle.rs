//! Bundles: announcements and polls fetch the current bundle for our tool type (a canary cell is served
//! the canary); a fetched envelope is verified against the pinned key and waits as `pending` for the next
//! gap between swabs (the worker switches it in), or is refused with the reason, the old bundle kept.

use std::sync::Arc;

use swab_common::bundle::{BundlePayload, SignedBundle};
use swab_common::proto::{
    self, BundleAnnouncement, BundleRefusalReport, BundleUnchanged, ProtoError, SealContext,
};
use zenoh::sample::Sample;

use crate::fleet::durable::DurableState;
use crate::fleet::error::{FleetError, HandlerError};
use crate::fleet::link::{Inbound, Link};
use crate::fleet::shared::{lock, Bundles, Shared};
use crate::fleet::{now_ms, now_s, AgentConfig};

/// One announcement sample, parsed.
pub(crate) struct Announce {
    inbound: Inbound,
    announcement: Result<BundleAnnouncement, ProtoError>,
}

impl Announce {
    pub fn parse(sample: &Sample) -> Self {
        let inbound = Inbound::of_sample(sample);
        Announce { announcement: proto::decode(&inbound.payload), inbound }
    }

    pub fn version(&self) -> Option<u64> {
        self.announcement.as_ref().ok().map(|a| a.version)
    }

    /// Fetches the announced bundle unless it is another cell's canary or the very bundle we run.
    pub async fn apply<P: BundlePayload + Send + Sync + 'static>(
        self,
        link: &mut Link<P>,
    ) -> Result<(), HandlerError> {
        link.check_coordinator_seal(SealContext::Put(&self.inbound.key), &self.inbound)?;
        let a = self.announcement.map_err(HandlerError::malformed("bundle announcement"))?;
        let cfg = &link.shared.cfg;
        // A canary for another cell: ours stays until the rollout reaches us.
        if a.canary.as_ref().is_some_and(|c| (&c.plant, &c.cell) != (&cfg.plant, &cfg.cell)) {
            return Ok(());
        }
        // Known means the very bundle we run: same version and payload (a rollback re-issues an old payload
        // under a new version; a stale or clashing one is fetched so that its refusal is reported).
        let known = lock(&link.shared.bundles).newest().is_some_and(|v| {
            v.manifest.version == a.version && v.manifest.payload_sha256 == a.payload_sha256
        });
        if !known {
            poll(link).await;
        }
        Ok(())
    }
}

/// Asks for the current bundle and offers what comes back; no answer, or the coordinator's word that the
/// bundle this cell holds is the one to run ([`BundleUnchanged`]), leaves everything as it is.
pub(crate) async fn poll<P: BundlePayload + Send + Sync + 'static>(link: &mut Link<P>) {
    let Some(reply) = link.fetch_bundle().await else { return };
    if let Ok(unchanged) = proto::decode::<BundleUnchanged>(&reply) {
        // Only an answer about the bundle this cell holds means "keep it"; any other changes nothing either.
        if !unchanged.confirms(link.held_bundle().as_ref()) {
            let cfg = &link.shared.cfg;
            tracing::warn!(
                plant = %cfg.plant,
                cell = %cfg.cell,
                "bundle poll: the reply names {} v{}, not the bundle this cell holds; ignored",
                unchanged.tool_type,
                unchanged.version
            );
        }
        return;
    }
    link.publish_status |= offer(&link.shared, &reply);
}

/// Verifies a fetched envelope; an accepted bundle waits in `pending` for the next gap between swabs.
/// Returns whether the status changed (a bundle pending, or a refusal to report).
pub(crate) fn offer<P: BundlePayload>(shared: &Shared<P>, envelope: &[u8]) -> bool {
    let cfg = &shared.cfg;
    let mut b = lock(&shared.bundles);
    let current_version = b.newest().map(|v| v.manifest.version);
    let current_digest = b.newest().map(|v| v.manifest.payload_sha256.clone());
    let parsed = SignedBundle::from_json(envelope);
    if let Ok(sb) = &parsed {
        // The bundle we already run, served again: nothing to do, nothing to refuse.
        if Some(sb.manifest.version) == current_version
            && Some(&sb.manifest.payload_sha256) == current_digest.as_ref()
        {
            return false;
        }
    }
    let version = parsed.as_ref().ok().map(|sb| sb.manifest.version);
    let verified =
        parsed.and_then(|sb| sb.verify::<P>(&cfg.pinned_key, current_version, &cfg.tool_type, now_s()));
    match verified {
        Ok(v) => {
            crate::fleet::oplog::bundle_accepted(cfg, v.manifest.version, &v.manifest.payload_sha256);
            b.pending = Some((Arc::new(v), envelope.to_vec()));
            b.refusal = None;
            drop(b);
            shared.wake.notify_all();
        }
        Err(e) => {
            let reason = e.to_string();
            // Polls serve the same refused bundle again and again: log it once.
            if b.refusal.as_ref().is_none_or(|r| (r.version, &r.reason) != (version, &reason)) {
                crate::fleet::oplog::bundle_refused(cfg, version, &reason, current_version);
            }
            b.refusal = Some(BundleRefusalReport {
                tool_type: cfg.tool_type.clone(),
                version,
                reason,
                at_ms: now_ms(),
            });
        }
    }
    true
}

/// The bundle switched in before the restart, re-verified (it may have expired meanwhile); a saved
/// bundle that no longer verifies is reported as refused and the cell starts without one.
pub(crate) fn restore<P: BundlePayload>(
    state: &DurableState,
    config: &AgentConfig,
) -> Result<Bundles<P>, FleetError> {
    let mut bundles = Bundles { current: None, pending: None, refusal: None };
    if let Some(envelope) = state.load_bundle(&config.tool_type)? {
        match SignedBundle::from_json(&envelope)
            .and_then(|b| b.verify::<P>(&config.pinned_key, None, &config.tool_type, now_s()))
        {
            Ok(v) => bundles.current = Some((Arc::new(v), envelope)),
            Err(e) => {
                bundles.refusal = Some(BundleRefusalReport {
                    tool_type: config.tool_type.clone(),
                    version: None,
                    reason: format!("saved bundle no longer valid: {e}"),
                    at_ms: now_ms(),
                })
            }
        }
    }
    Ok(bundles)
}
