//! `sites`: the sites of a plant (or all) and zone (or all), each with its newest samples and their trend.

use swab_common::proto::{SitesQuery, SitesReply};

use crate::core::{lock, Core};
use crate::CoordError;

pub(super) fn handle(core: &Core, q: SitesQuery) -> Result<SitesReply, CoordError> {
    let sites = lock(&core.store).site_histories(q.plant.as_deref(), q.zone, q.last, &core.cfg.quality)?;
    Ok(SitesReply { sites })
}
