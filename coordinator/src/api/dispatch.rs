//! `round/dispatch`: a sampling round over the chosen sites of each plant, one task per site.

use swab_common::proto::{DispatchRoundReply, DispatchRoundRequest, SiteSelection};

use crate::core::{lock, now_ms, Core};
use crate::CoordError;

/// `operator`: who sealed the dispatch, recorded on the round for its samples' chain of custody.
pub(super) fn handle(
    core: &Core,
    operator: Option<&str>,
    req: DispatchRoundRequest,
) -> Result<DispatchRoundReply, CoordError> {
    let mut store = lock(&core.store);
    let round_id = req.round_id.clone().unwrap_or_else(|| format!("r{}", now_ms()));
    // Every plant's sites first, so that a round out of bounds changes nothing.
    let mut sites = Vec::new();
    for p in &req.plants {
        let chosen = match &p.selection {
            SiteSelection::Sites { sites } => sites.clone(),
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
    let unknown = sites.iter().find_map(|(plant, s)| core.cfg.sites.refusal(plant, &s.id));
    if let Some(why) = unknown.or_else(|| core.cfg.dispatch.refusal(req.target_force_n, sites.len())) {
        tracing::warn!(round = %round_id, "round refused: {why}");
        return Err(CoordError::Request(why));
    }
    for p in &req.plants {
        if let SiteSelection::Sites { sites } = &p.selection {
            for s in sites {
                store.upsert_site(&p.plant, s)?;
            }
        }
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
    if let Some(op) = operator {
        store.set_round_dispatcher(&round_id, op)?;
    }
    drop(store);
    core.kick.notify_one();
    Ok(DispatchRoundReply { round_id, tasks })
}

#[cfg(test)]
mod tests {
    use crate::DispatchLimits;

    #[test]
    fn a_round_outside_the_limits_is_refused_with_the_setting_to_change() {
        let l = DispatchLimits::default();
        assert_eq!(l.refusal(10.0, 12), None);
        assert_eq!(l.refusal(l.max_target_force_n, l.max_round_tasks), None);
        for bad in [40.0, 0.5, -3.0, f64::NAN, f64::INFINITY] {
            let why = l.refusal(bad, 1).expect("refused");
            assert!(why.contains("max_target_force_n"), "{why}");
        }
        let why = l.refusal(10.0, 3000).expect("refused");
        assert!(why.contains("3000 sites") && why.contains("max_round_tasks"), "{why}");
    }
}
