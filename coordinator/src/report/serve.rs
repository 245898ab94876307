//! The report endpoint `swab/_coord/report`: what `swabctl report` and `swabctl recordings get` need from
//! the store (a round's tasks, sites and results; where a task ran), answered as [`ApiReply`] JSON.
//!
//! It runs next to [`crate::run`] on its own store connection (SQLite WAL: readers never block the
//! coordinator's writes). `run`'s catch-all API queryable leaves this key to it.

use swab_common::proto::{self, ApiReply, CoordEndpoint, ReportQuery, ReportRequest, PROTO_VERSION};
use tokio::sync::watch;
use zenoh::bytes::Encoding;

use super::{round_data, task_location, ReportError};
use crate::store::Store;

/// The reply to one report query (JSON of `ApiReply<RoundData>` or `ApiReply<TaskLocation>`).
pub fn answer(store: &Store, payload: &[u8]) -> Vec<u8> {
    fn reply<T: serde::Serialize>(r: Result<T, ReportError>) -> Vec<u8> {
        let r = match r {
            Ok(body) => ApiReply::Ok { proto: PROTO_VERSION, body },
            Err(e) => ApiReply::Err { proto: PROTO_VERSION, error: e.to_string() },
        };
        serde_json::to_vec(&r).unwrap_or_default()
    }
    match proto::decode::<ReportRequest>(payload) {
        Ok(ReportRequest { query: ReportQuery::Round { round_id }, .. }) => {
            reply(round_data(store, &round_id))
        }
        Ok(ReportRequest { query: ReportQuery::Task { task_id }, .. }) => {
            reply(task_location(store, &task_id))
        }
        Err(e) => reply::<()>(Err(ReportError::BadQuery(e))),
    }
}

/// Serves `swab/_coord/report` from `store` until `shutdown` turns true.
pub async fn serve(
    session: zenoh::Session,
    store: Store,
    mut shutdown: watch::Receiver<bool>,
) -> Result<(), ReportError> {
    let key = proto::coord_key(CoordEndpoint::Report);
    let queryable = session
        .declare_queryable(&key)
        .await
        .map_err(|source| ReportError::Zenoh { what: format!("declaring {key}"), source })?;
    loop {
        tokio::select! {
            _ = shutdown.changed() => return Ok(()),
            q = queryable.recv_async() => {
                let Ok(q) = q else { return Ok(()) };
                let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let body = answer(&store, &payload);
                if let Err(e) = q.reply(&key, body).encoding(Encoding::APPLICATION_JSON).await {
                    tracing::debug!("report reply failed: {e}");
                }
            }
        }
    }
}
