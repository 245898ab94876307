//! `reconcile`: an agent starting with a queue asks which of its queued attempts were superseded.

use swab_common::proto::{ReconcileReply, ReconcileRequest, PROTO_VERSION};

use crate::core::{lock, Core};
use crate::CoordError;

pub(super) fn handle(core: &Core, r: ReconcileRequest) -> Result<ReconcileReply, CoordError> {
    let cancel = lock(&core.store).superseded_among(&r.queued)?;
    Ok(ReconcileReply { proto: PROTO_VERSION, cancel })
}
