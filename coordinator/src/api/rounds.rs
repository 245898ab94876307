//! `rounds`: list the rounds with their progress, show one, cancel one (recorded with the reason; the
//! cells drop its queued attempts when they reconcile).

use swab_common::proto::{RoundCommand, RoundCommandReply, RoundCommandRequest};

use crate::core::{lock, now_ms, Core};
use crate::CoordError;

pub(super) fn handle(core: &Core, r: RoundCommandRequest) -> Result<RoundCommandReply, CoordError> {
    let store = &mut lock(&core.store);
    let rounds = match r.command {
        RoundCommand::List => store.round_views(None)?,
        RoundCommand::Show { round_id } => store.round_views(Some(&round_id))?,
        RoundCommand::Cancel { round_id, reason } => {
            let cancelled = store.cancel_round(&round_id, &reason, now_ms())?;
            // Offers of the round awaiting an answer are not sent again.
            lock(&core.uncertain).retain(|t| t.round_id != round_id);
            tracing::warn!(round = %round_id, cancelled, "round cancelled by the manager: {reason}");
            store.round_views(Some(&round_id))?
        }
    };
    Ok(RoundCommandReply { rounds })
}
