//! `round/retry`: the manager sends incomplete tasks back to pending (all or nothing).

use swab_common::proto::{RetryReply, RetryRequest};

use crate::core::{lock, Core};
use crate::CoordError;

pub(super) fn handle(core: &Core, r: RetryRequest) -> Result<RetryReply, CoordError> {
    let retried = lock(&core.store).retry_incomplete(r.round_id.as_deref(), &r.task_ids)?;
    tracing::info!("the manager retried {} incomplete tasks: {retried:?}", retried.len());
    core.kick.notify_one();
    Ok(RetryReply { retried })
}
