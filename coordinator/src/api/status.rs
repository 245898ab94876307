//! `status`: every cell (live, last status, open attempts), pending tasks, current bundles, rollouts.

use swab_common::proto::{CellView, FleetStatus};

use crate::core::{lock, Core};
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
    Ok(FleetStatus {
        cells,
        pending_tasks: store.count_tasks(TaskState::Pending)?,
        current_bundles: store.current_bundles()?,
        rollouts: learning::views(&store)?,
    })
}
