//! `round/dispatch`: a sampling round over the chosen sites of each plant, one task per site.

use swab_common::proto::{DispatchRoundReply, DispatchRoundRequest, SiteSelection};

use crate::core::{lock, now_ms, Core};
use crate::CoordError;

pub(super) fn handle(core: &Core, req: DispatchRoundRequest) -> Result<DispatchRoundReply, CoordError> {
    let mut store = lock(&core.store);
    let round_id = req.round_id.clone().unwrap_or_else(|| format!("r{}", now_ms()));
    let mut sites = Vec::new();
    for p in &req.plants {
        let chosen = match &p.selection {
            SiteSelection::Sites { sites } => {
                for s in sites {
                    store.upsert_site(&p.plant, s)?;
                }
                sites.clone()
            }
            SiteSelection::Zone { zone } => store.sites(&p.plant, Some(*zone))?,
            SiteSelection::All => store.sites(&p.plant, None)?,
        };
        if chosen.is_empty() {
            return Err(CoordError::Request(format!(
                "plant {} has no site matching {:?}",
                p.plant, p.selection
            )));
        }
        sites.extend(chosen.into_iter().map(|s| (p.plant.clone(), s)));
    }
    let request_json = serde_json::to_string(&req).unwrap_or_default();
    let tasks = store.create_round(
        &round_id,
        &request_json,
        &sites,
        &req.tool_type,
        req.target_force_n,
        &req.plan,
        req.min_bundle_version,
        now_ms(),
    )?;
    drop(store);
    core.kick.notify_one();
    Ok(DispatchRoundReply { round_id, tasks })
}
