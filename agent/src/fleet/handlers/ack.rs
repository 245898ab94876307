//! Result acknowledgements: the coordinator committed a result, so it leaves the outbox (never before).

use swab_common::bundle::BundlePayload;
use swab_common::proto::{self, ProtoError, ResultAck};
use zenoh::sample::Sample;

use crate::fleet::error::HandlerError;
use crate::fleet::link::Link;
use crate::fleet::shared::lock;

/// One acknowledgement sample, parsed.
pub(crate) struct Ack(Result<ResultAck, ProtoError>);

impl Ack {
    pub fn parse(sample: &Sample) -> Self {
        Ack(proto::decode(&sample.payload().to_bytes()))
    }

    /// The acknowledged result's idempotency key.
    pub fn task(&self) -> Option<&str> {
        self.0.as_ref().ok().map(|a| a.idempotency_key.as_str())
    }

    /// Drops the result from the outbox; nothing is written once an abort is asked (as if dead).
    pub fn apply<P: BundlePayload>(self, link: &mut Link<P>) -> Result<(), HandlerError> {
        if self.acknowledge(link)? {
            link.publish_status = true;
        }
        Ok(())
    }

    /// Drops the result from the outbox; returns whether it was there.
    pub fn acknowledge<P: BundlePayload>(self, link: &Link<P>) -> Result<bool, HandlerError> {
        let ack = self.0.map_err(HandlerError::malformed("result ack"))?;
        if link.shared.aborting() {
            return Ok(false);
        }
        Ok(lock(&link.shared.state).acknowledge(&ack.idempotency_key)?)
    }
}
