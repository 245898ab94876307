//! Result acknowledgements: the coordinator committed a result, so it leaves the outbox (never before).

use swab_common::bundle::BundlePayload;
use swab_common::proto::{self, ProtoError, ResultAck, SealContext};
use zenoh::sample::Sample;

use crate::fleet::error::HandlerError;
use crate::fleet::link::{Inbound, Link};
use crate::fleet::shared::lock;

/// One acknowledgement sample, parsed.
pub(crate) struct Ack {
    inbound: Inbound,
    ack: Result<ResultAck, ProtoError>,
}

impl Ack {
    pub fn parse(sample: &Sample) -> Self {
        let inbound = Inbound::of_sample(sample);
        Ack { ack: proto::decode(&inbound.payload), inbound }
    }

    /// The acknowledged result's idempotency key.
    pub fn task(&self) -> Option<&str> {
        self.ack.as_ref().ok().map(|a| a.idempotency_key.as_str())
    }

    /// Drops the result from the outbox; nothing is written once an abort is asked (as if dead). Only an
    /// acknowledgement sealed by the pinned coordinator key counts: a forged one would lose the result.
    pub fn apply<P: BundlePayload>(self, link: &mut Link<P>) -> Result<(), HandlerError> {
        if self.acknowledge(link)? {
            link.publish_status = true;
        }
        Ok(())
    }

    /// Drops the result from the outbox when the ack is sealed by the coordinator; returns whether it was
    /// there.
    pub fn acknowledge<P: BundlePayload>(self, link: &mut Link<P>) -> Result<bool, HandlerError> {
        link.check_coordinator_seal(SealContext::Put(&self.inbound.key), &self.inbound)?;
        let ack = self.ack.map_err(HandlerError::malformed("result ack"))?;
        if link.shared.aborting() {
            return Ok(false);
        }
        Ok(lock(&link.shared.state).acknowledge(&ack.idempotency_key)?)
    }
}
