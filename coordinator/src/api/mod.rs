//! The `swabctl` API under `swab/_coord/`: a query's key and payload parse into a [`Request`], one handler
//! per endpoint (one file each) answers it, and the answer goes back as an [`ApiReply`]. The round report
//! endpoint is served by [`crate::report::serve`] on its own store connection.

mod bundles;
mod dispatch;
mod reconcile;
mod results;
mod retry;
mod rounds;
mod status;

use swab_common::proto::{
    self, ApiReply, BundleCommandRequest, CoordEndpoint, DispatchRoundRequest, ReconcileRequest,
    ResultsQuery, RetryRequest, RoundCommandRequest, PROTO_VERSION,
};
use zenoh::bytes::Encoding;

use crate::core::Core;
use crate::CoordError;

/// The endpoints [`Request::parse`] knows, with the report's (served elsewhere).
const ENDPOINTS: [CoordEndpoint; 8] = [
    CoordEndpoint::Dispatch,
    CoordEndpoint::Status,
    CoordEndpoint::Results,
    CoordEndpoint::Bundles,
    CoordEndpoint::Reconcile,
    CoordEndpoint::Retry,
    CoordEndpoint::Rounds,
    CoordEndpoint::Report,
];

/// One API request, parsed.
#[derive(Debug)]
pub(crate) enum Request {
    Dispatch(DispatchRoundRequest),
    Status,
    Results(ResultsQuery),
    Reconcile(ReconcileRequest),
    Retry(RetryRequest),
    Rounds(RoundCommandRequest),
    Bundles(BundleCommandRequest),
}

impl Request {
    /// Parses a query on `key` with `payload`; `None` for the round report's endpoint (not ours to
    /// answer). An unknown key or a payload that does not decode is refused with the reason.
    pub(crate) fn parse(key: &str, payload: &[u8]) -> Result<Option<Request>, CoordError> {
        let endpoint = ENDPOINTS
            .into_iter()
            .find(|e| proto::coord_key(*e) == key)
            .ok_or_else(|| CoordError::Request(format!("unknown endpoint {key}")))?;
        Ok(Some(match endpoint {
            CoordEndpoint::Report => return Ok(None),
            CoordEndpoint::Dispatch => Request::Dispatch(proto::decode(payload)?),
            CoordEndpoint::Status => Request::Status,
            CoordEndpoint::Results => Request::Results(proto::decode(payload)?),
            CoordEndpoint::Reconcile => Request::Reconcile(proto::decode(payload)?),
            CoordEndpoint::Retry => Request::Retry(proto::decode(payload)?),
            CoordEndpoint::Rounds => Request::Rounds(proto::decode(payload)?),
            CoordEndpoint::Bundles => Request::Bundles(proto::decode(payload)?),
        }))
    }

    /// Answers the request; `None`: no reply is sent (a reconcile the coordinator cannot answer, so the
    /// agent keeps its queue and asks again at its next start).
    pub(crate) async fn apply(self, core: &Core, session: &zenoh::Session) -> Option<Vec<u8>> {
        Some(match self {
            Request::Dispatch(r) => api(dispatch::handle(core, r)),
            Request::Status => api(status::handle(core)),
            Request::Results(r) => api(results::handle(core, r)),
            Request::Retry(r) => api(retry::handle(core, r)),
            Request::Rounds(r) => api(rounds::handle(core, r)),
            Request::Bundles(r) => api(bundles::handle(core, session, r).await),
            Request::Reconcile(r) => match reconcile::handle(core, r) {
                Ok(reply) => proto::encode(&reply),
                Err(e) => {
                    tracing::warn!("reconcile refused: {e}");
                    return None;
                }
            },
        })
    }
}

/// Serves one query under `swab/_coord/`.
pub(crate) async fn serve(core: &Core, session: &zenoh::Session, q: &zenoh::query::Query) {
    let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let body = match Request::parse(q.key_expr().as_str(), &payload) {
        Ok(None) => return,
        Ok(Some(r)) => r.apply(core, session).await,
        // A reconcile that does not parse gets no reply, like one that cannot be answered.
        Err(e) if q.key_expr().as_str() == proto::coord_key(CoordEndpoint::Reconcile) => {
            tracing::warn!("reconcile refused: {e}");
            None
        }
        Err(e) => Some(api::<()>(Err(e))),
    };
    if let Some(bytes) = body {
        reply(q, bytes).await;
    }
}

/// The API's reply envelope around a handler's answer.
fn api<T: serde::Serialize>(r: Result<T, CoordError>) -> Vec<u8> {
    let reply = match r {
        Ok(body) => ApiReply::Ok { proto: PROTO_VERSION, body },
        Err(e) => ApiReply::Err { proto: PROTO_VERSION, error: e.to_string() },
    };
    serde_json::to_vec(&reply).unwrap_or_default()
}

/// Replies to a query; a failed reply is the asker's timeout, logged at debug.
pub(crate) async fn reply(q: &zenoh::query::Query, bytes: Vec<u8>) {
    if let Err(e) = q.reply(q.key_expr().clone(), bytes).encoding(Encoding::APPLICATION_JSON).await {
        tracing::debug!("reply failed: {e}");
    }
}
