//! `cell/clear`: an enrolled operator clears a cell's latched fault, with a reason. The coordinator relays
//! it to the cell, sealed, with the operator's name; the cell's sealed answer says what it cleared.

use swab_common::proto::{
    self, Channel, ClearFaultCommand, ClearFaultReply, ClearFaultRequest, PROTO_VERSION,
};

use crate::core::Core;
use crate::CoordError;

pub(super) async fn handle(
    core: &Core,
    session: &zenoh::Session,
    operator: &str,
    r: ClearFaultRequest,
) -> Result<ClearFaultReply, CoordError> {
    if !core.is_live(&r.plant, &r.cell) {
        return Err(CoordError::Request(format!(
            "{}/{} is not connected: its fault can be cleared only while it runs (or by restarting it)",
            r.plant, r.cell
        )));
    }
    let cmd = ClearFaultCommand {
        proto: PROTO_VERSION,
        plant: r.plant.clone(),
        cell: r.cell.clone(),
        operator: operator.into(),
        reason: r.reason.clone(),
    };
    let reply = core
        .query_cell::<ClearFaultReply>(
            session,
            &r.plant,
            &r.cell,
            Channel::Clear,
            proto::encode(&cmd),
            core.cfg.offer_timeout,
        )
        .await?
        .ok_or_else(|| {
            CoordError::Request(format!("{}/{} did not answer the fault clearing in time", r.plant, r.cell))
        })?;
    match &reply.cleared {
        Some(fault) => tracing::warn!(
            plant = %r.plant, cell = %r.cell, operator,
            "operator {operator} cleared the fault of {}/{} ({fault}): {:?}", r.plant, r.cell, r.reason
        ),
        None => {
            tracing::info!(plant = %r.plant, cell = %r.cell, operator, "{}/{} was not faulted", r.plant, r.cell)
        }
    }
    core.kick.notify_one();
    Ok(reply)
}
