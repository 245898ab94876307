//! `samples`: a sample's record (custody, quality verdict, lab results), every record of a round, a lab
//! result entered by an operator (sealed and audited), and the follow-up round a positive calls for.

use swab_common::proto::{LabResult, SampleCommand, SampleCommandReply, SampleCommandRequest};

use crate::core::{lock, now_ms, Core};
use crate::samples::follow_up;
use crate::store::SampleFilter;
use crate::CoordError;

pub(super) fn handle(
    core: &Core,
    operator: Option<&str>,
    r: SampleCommandRequest,
) -> Result<SampleCommandReply, CoordError> {
    let store = lock(&core.store);
    let criteria = &core.cfg.quality;
    let reply = |samples| SampleCommandReply { samples, follow_up: None };
    Ok(match r.command {
        SampleCommand::Show { sample_id } => reply(vec![store.sample_record(&sample_id, criteria)?]),
        SampleCommand::List { round_id } => {
            let filter = round_id.as_deref().map_or(SampleFilter::All, SampleFilter::Round);
            reply(store.sample_records(filter, criteria)?)
        }
        SampleCommand::LabResult { sample_id, verdict, organism, note } => {
            let operator = operator
                .ok_or_else(|| CoordError::NotOperator("entering a lab result needs an operator".into()))?;
            let lab =
                LabResult { verdict, organism, note, entered_by: operator.into(), entered_at_ms: now_ms() };
            let record = store.record_lab_result(&sample_id, &lab, criteria)?;
            let c = &record.custody;
            tracing::info!(
                plant = %c.plant, cell = %c.cell, task = %c.task_id, sample = %sample_id, operator,
                "lab result for sample {sample_id}: {} {}", verdict.as_str(), lab.organism
            );
            reply(vec![record])
        }
        SampleCommand::FollowUp { sample_id } => {
            let record = store.sample_record(&sample_id, criteria)?;
            let proposal = follow_up(&store, &record)?;
            SampleCommandReply { samples: vec![record], follow_up: Some(proposal) }
        }
    })
}
