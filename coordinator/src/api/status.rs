//! `status`: every cell (live, last status, open attempts), pending and assigned tasks, the unassignable
//! and stuck ones with their reasons, current bundles, rollouts.

use swab_common::proto::{CellView, FleetStatus};

use crate::core::{lock, now_ms, Core};

/// At most this many unassignable and stuck tasks are listed (the oldest).
const LISTED: usize = 50;
use crate::store::TaskState;
use crate::{learning, CoordError};

pub(super) fn handle(core: &Core) -> Result<FleetStatus, CoordError> {
    let store = lock(&core.store);
    let cells = store
        .cells()?
        .into_iter()
        .map(|c| CellView {
            plant: c.plant,
            cell: c.cell,
            live: c.live,
            last_status: c.status,
            open_attempts: c.open_attempts,
        })
        .collect();
    let stuck_before = now_ms().saturating_sub(core.cfg.stuck_after.as_millis() as u64);
    Ok(FleetStatus {
        cells,
        pending_tasks: store.count_tasks(TaskState::Pending)?,
        assigned_tasks: store.count_tasks(TaskState::Assigned)?,
        unassignable: store.unassignable_tasks(LISTED)?,
        stuck: store.stuck_tasks(stuck_before, LISTED)?,
        current_bundles: store.current_bundles()?,
        rollouts: learning::views(&store)?,
    })
}
