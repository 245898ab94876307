//! `results`: the stored results, of one round or all.

use swab_common::proto::{ResultsQuery, ResultsReply};

use crate::core::{lock, Core};
use crate::CoordError;

pub(super) fn handle(core: &Core, q: ResultsQuery) -> Result<ResultsReply, CoordError> {
    Ok(ResultsReply { results: lock(&core.store).results(q.round_id.as_deref())? })
}
