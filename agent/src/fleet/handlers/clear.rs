//! Clearing a latched fault: a person's act, relayed by the coordinator from an enrolled operator (with the
//! operator's name and reason) and sealed by it. The cell clears its latch, logs who cleared what and why,
//! and answers with the fault it cleared; the worker may then start swabs again.

use swab_common::bundle::BundlePayload;
use swab_common::proto::{self, ClearFaultCommand, ClearFaultReply, SealContext, PROTO_VERSION};
use zenoh::bytes::Encoding;
use zenoh::query::Query;

use crate::fleet::error::HandlerError;
use crate::fleet::link::{Inbound, Link};
use crate::fleet::shared::lock;

/// A clear-fault query.
pub(crate) struct Clear {
    query: Query,
}

impl Clear {
    pub fn parse(query: Query) -> Self {
        Clear { query }
    }

    /// Clears the latch when the command is sealed by the coordinator and names this cell; answers sealed.
    pub async fn apply<P: BundlePayload>(self, link: &mut Link<P>) -> Result<(), HandlerError> {
        let inbound = Inbound::of_query(&self.query);
        let seal = link.check_coordinator_seal(SealContext::Query(&inbound.key), &inbound)?;
        let cmd: ClearFaultCommand =
            proto::decode(&inbound.payload).map_err(HandlerError::malformed("clear-fault command"))?;
        let shared = &link.shared;
        let (plant, cell) = (shared.cfg.plant.clone(), shared.cfg.cell.clone());
        if (cmd.plant.as_str(), cmd.cell.as_str()) != (plant.as_str(), cell.as_str()) {
            return Err(HandlerError::malformed("clear-fault command")(proto::ProtoError::BadField {
                field: "cell",
                why: format!("names {}/{}, this is {plant}/{cell}", cmd.plant, cmd.cell),
            }));
        }
        let cleared = lock(&shared.fault).take();
        match &cleared {
            Some(f) => {
                tracing::warn!(
                    plant = %plant, cell = %cell, task = %f.task.task_id, operator = %cmd.operator,
                    "fault cleared by operator {}: {:?}; it latched at {} ms in task {}#{}: {}; the cell takes \
                     work again",
                    cmd.operator, cmd.reason, f.since_ms, f.task.task_id, f.task.attempt, f.fault
                );
                shared.wake.notify_all();
            }
            None => tracing::info!(
                plant = %plant, cell = %cell, operator = %cmd.operator,
                "operator {} asked to clear a fault, but the cell is not faulted", cmd.operator
            ),
        }
        link.publish_status = true;
        let reply = proto::encode(&ClearFaultReply {
            proto: PROTO_VERSION,
            plant,
            cell,
            cleared: cleared.map(|f| f.fault),
        });
        let (attachment, _) =
            link.seal(SealContext::Reply { key: &inbound.key, request_seq: seal.seq }, &reply);
        self.query
            .reply(self.query.key_expr().clone(), reply)
            .encoding(Encoding::APPLICATION_JSON)
            .attachment(attachment)
            .await
            .map_err(HandlerError::Reply)
    }
}
