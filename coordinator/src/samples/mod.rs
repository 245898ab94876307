//! Sample records beyond the store: the swab-quality verdict ([`QualityCriteria`]), the follow-up round a
//! positive lab result calls for ([`follow_up`]), and sampling times as people and exports read them
//! ([`local_time`], [`rfc3339`]), and as terminal text ([`sample_text`], [`sites_text`]). The data access is in [`crate::store`] (`sample_records`,
//! `site_histories`, `record_lab_result`); the API handlers in `api/samples.rs` and `api/sites.rs`.

mod quality;
mod text;

pub use quality::{failed_reasons, QualityCriteria};
pub use text::{follow_up_text, sample_text, sites_text};

use swab_common::proto::{
    stable_hash, DispatchRoundRequest, FollowUpProposal, LabVerdict, PlantSelection, SampleRecord,
    SiteSelection, PROTO_VERSION,
};

use crate::store::{Store, StoreError};

/// The follow-up round after a positive sample, as environmental-monitoring programmes run it: the positive
/// site first, then its neighbours (every other site of its plant in the same hygienic zone), swabbed with
/// the positive sample's tool, force and plan. Refused, saying why, for a sample whose lab result in force
/// is not positive. Its round id is fixed by the sample, so a second dispatch of it is refused.
pub fn follow_up(store: &Store, record: &SampleRecord) -> Result<FollowUpProposal, StoreError> {
    let c = &record.custody;
    let lab = match record.lab_result() {
        Some(l) if l.verdict == LabVerdict::Positive => l,
        Some(_) => {
            return Err(StoreError::Invalid(format!(
                "sample {} is negative: no follow-up round is called for",
                c.sample_id
            )))
        }
        None => {
            return Err(StoreError::Invalid(format!(
                "sample {} has no lab result yet: a follow-up round follows a positive",
                c.sample_id
            )))
        }
    };
    let site = record.site.clone().ok_or_else(|| {
        StoreError::NotFound(format!("site {}/{} is no longer registered", c.plant, c.site_id))
    })?;
    let mut sites = vec![site.clone()];
    sites.extend(store.sites(&c.plant, Some(site.zone))?.into_iter().filter(|s| s.id != site.id));
    let neighbours = sites.len() - 1;
    let round_id = follow_up_round_id(&c.task_id);
    Ok(FollowUpProposal {
        sample_id: c.sample_id.clone(),
        reason: format!(
            "{} positive on {}/{} (zone {}): re-swab the site and its {neighbours} neighbour(s) in zone {}",
            lab.organism, c.plant, c.site_id, site.zone, site.zone
        ),
        request: DispatchRoundRequest {
            proto: PROTO_VERSION,
            round_id: Some(round_id),
            plants: vec![PlantSelection {
                plant: c.plant.clone(),
                selection: SiteSelection::Sites { sites },
            }],
            tool_type: record.tool_type.clone(),
            target_force_n: record.target_force_n,
            plan: store.task_plan(&c.task_id)?,
            min_bundle_version: None,
        },
    })
}

/// `followup-<task>`, or a hash of it where that would pass the 64-character id limit.
fn follow_up_round_id(task_id: &str) -> String {
    let id = format!("followup-{task_id}");
    if id.len() <= 64 {
        id
    } else {
        format!("followup-{:016x}", stable_hash(task_id))
    }
}

/// A Unix-ms instant as local time with its zone, for people: `2026-12-21 16:40:05 CET`. Falls back to
/// UTC where the system's zone is unknown.
pub fn local_time(ms: u64) -> String {
    match jiff::Timestamp::from_millisecond(ms as i64) {
        Ok(t) => t.to_zoned(jiff::tz::TimeZone::system()).strftime("%Y-%m-%d %H:%M:%S %Z").to_string(),
        Err(_) => format!("(invalid time {ms} ms)"),
    }
}

/// A Unix-ms instant in RFC 3339 (UTC, millisecond precision), for exports: `2026-12-21T15:40:05.123Z`.
pub fn rfc3339(ms: u64) -> String {
    match jiff::Timestamp::from_millisecond(ms as i64) {
        Ok(t) => format!("{t:.3}"),
        Err(_) => format!("(invalid time {ms} ms)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_read_as_rfc3339_and_local_with_a_zone() {
        // 2026-12-21T15:40:05.123Z
        let ms = 1_797_867_605_123;
        assert_eq!(rfc3339(ms), "2026-12-21T15:40:05.123Z");
        let local = local_time(ms);
        assert!(local.starts_with("2026-12-2") && local.len() > "2026-12-21 15:40:05".len(), "{local}");
        assert!(follow_up_round_id(&"t".repeat(70)).len() <= 64);
        assert_eq!(follow_up_round_id("r1-0003"), "followup-r1-0003");
    }
}
