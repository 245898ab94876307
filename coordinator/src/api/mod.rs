//! The `swabctl` API under `swab/_coord/`: a query's key and payload parse into a [`Request`], one handler
//! per endpoint (one file each) answers it, and the answer goes back as an [`ApiReply`]. The round report
//! endpoint is served by [`crate::report::serve`] on its own store connection.

mod bundles;
mod clear;
mod dispatch;
mod reconcile;
mod results;
mod retry;
mod rounds;
mod samples;
mod sites;
mod status;

use swab_common::proto::{
    self, ApiReply, BundleCommand, BundleCommandRequest, ClearFaultRequest, CoordEndpoint,
    DispatchRoundRequest, ReconcileRequest, ResultsQuery, RetryRequest, RoundCommand, RoundCommandRequest,
    SampleCommand, SampleCommandRequest, SitesQuery, PROTO_VERSION,
};
use zenoh::bytes::Encoding;

use crate::core::{lock, now_ms, Core};
use crate::ratelimit::Peer;
use crate::CoordError;

/// The endpoints [`Request::parse`] knows, with the report's (served elsewhere).
const ENDPOINTS: [CoordEndpoint; 11] = [
    CoordEndpoint::Dispatch,
    CoordEndpoint::Status,
    CoordEndpoint::Results,
    CoordEndpoint::Bundles,
    CoordEndpoint::Reconcile,
    CoordEndpoint::Retry,
    CoordEndpoint::Rounds,
    CoordEndpoint::Report,
    CoordEndpoint::ClearFault,
    CoordEndpoint::Samples,
    CoordEndpoint::Sites,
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
    ClearFault(ClearFaultRequest),
    Samples(SampleCommandRequest),
    Sites(SitesQuery),
}

impl Request {
    /// What the request does to the fleet, for the audit trail; `None` for a read, which anyone who reaches
    /// the API may make. Every other request must be sealed by an enrolled operator.
    pub(crate) fn action(&self) -> Option<(&'static str, String)> {
        match self {
            Request::Dispatch(r) => Some((
                "round dispatch",
                format!(
                    "round {} at {} N over {} plant(s)",
                    r.round_id.as_deref().unwrap_or("(new)"),
                    r.target_force_n,
                    r.plants.len()
                ),
            )),
            Request::Retry(r) => {
                Some(("round retry", format!("round {:?}, tasks {:?}", r.round_id, r.task_ids)))
            }
            Request::Bundles(BundleCommandRequest { command, .. }) => match command {
                BundleCommand::List => None,
                BundleCommand::Publish { envelope } => Some((
                    "bundle publish",
                    format!(
                        "{} v{}",
                        envelope["manifest"]["tool_type"].as_str().unwrap_or("?"),
                        envelope["manifest"]["version"]
                    ),
                )),
                BundleCommand::Promote { tool_type, version } => {
                    Some(("bundle promote", format!("{tool_type} v{version}")))
                }
                BundleCommand::Rollback { tool_type } => Some(("bundle rollback", tool_type.clone())),
            },
            Request::ClearFault(r) => Some(("cell clear", format!("{}/{}: {:?}", r.plant, r.cell, r.reason))),
            Request::Rounds(RoundCommandRequest { command, .. }) => match command {
                RoundCommand::List | RoundCommand::Show { .. } => None,
                RoundCommand::Cancel { round_id, reason } => {
                    Some(("round cancel", format!("round {round_id}: {reason:?}")))
                }
            },
            Request::Samples(SampleCommandRequest { command, .. }) => match command {
                SampleCommand::LabResult { sample_id, verdict, organism, .. } => {
                    Some(("lab result", format!("sample {sample_id}: {} {organism}", verdict.as_str())))
                }
                SampleCommand::Show { .. } | SampleCommand::List { .. } | SampleCommand::FollowUp { .. } => {
                    None
                }
            },
            Request::Status | Request::Results(_) | Request::Reconcile(_) | Request::Sites(_) => None,
        }
    }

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
            CoordEndpoint::ClearFault => Request::ClearFault(proto::decode(payload)?),
            CoordEndpoint::Samples => Request::Samples(proto::decode(payload)?),
            CoordEndpoint::Sites => Request::Sites(proto::decode(payload)?),
        }))
    }

    /// Answers the request; `None`: no reply is sent (a reconcile the coordinator cannot answer, so the
    /// agent keeps its queue and asks again at its next start).
    /// `operator`: who sealed it, for the requests that need one ([`Request::action`]).
    pub(crate) async fn apply(
        self,
        core: &Core,
        session: &zenoh::Session,
        operator: Option<&str>,
    ) -> Option<Vec<u8>> {
        Some(match self {
            Request::ClearFault(r) => match operator {
                Some(op) => api(clear::handle(core, session, op, r).await),
                None => api::<()>(Err(CoordError::NotOperator("clearing a fault needs an operator".into()))),
            },
            Request::Dispatch(r) => api(dispatch::handle(core, operator, r)),
            Request::Samples(r) => api(samples::handle(core, operator, r)),
            Request::Sites(r) => api(sites::handle(core, r)),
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
    let key = q.key_expr().as_str();
    let peer = match q.attachment() {
        Some(a) => proto::unseal(Some(&a.to_bytes()), proto::SealContext::Query(key), &payload)
            .map_or(Peer::Unsealed, |s| Peer::Signer(s.signer.to_bytes())),
        None => Peer::Unsealed,
    };
    if let Err(wait) = core.limiter.check(peer, std::time::Instant::now()) {
        let who = match peer {
            Peer::Signer(k) => format!("key {}", hex::encode(&k[..8])),
            Peer::Unsealed => "unsealed queries".to_string(),
        };
        tracing::warn!(peer = %who, endpoint = key, "API query refused: {who} is over its rate limit");
        // A cell's reconcile gets no reply (it asks again); anyone else learns why and when to retry.
        if key != proto::coord_key(CoordEndpoint::Reconcile) {
            let e = CoordError::Request(format!(
                "rate limit: {who} asks faster than {} queries/s; retry in {} ms",
                core.cfg.api_rate.per_s,
                wait.as_millis().max(1)
            ));
            reply(core, q, api::<()>(Err(e))).await;
        }
        return;
    }
    let body = match Request::parse(key, &payload) {
        Ok(None) => return,
        // A cell's reconciliation is believed only when sealed by that cell's enrolled key.
        Ok(Some(Request::Reconcile(r))) => {
            let context = proto::SealContext::Query(key);
            match core.auth.check_cell_seal(&core.store, &r.plant, &r.cell, context, q.attachment(), &payload)
            {
                Ok(_) => Request::Reconcile(r).apply(core, session, None).await,
                Err(e) => {
                    tracing::warn!(plant = %r.plant, cell = %r.cell, "reconcile of {}/{} refused: {e}", r.plant, r.cell);
                    None
                }
            }
        }
        Ok(Some(r)) => match r.action() {
            None => r.apply(core, session, None).await,
            Some((action, detail)) => match core.auth.operator(&core.store, key, q.attachment(), &payload) {
                Ok(operator) => act(core, session, r, &operator, action, detail).await,
                Err(e) => {
                    tracing::warn!(action, "{action} refused: {e}");
                    Some(api::<()>(Err(e)))
                }
            },
        },
        // A reconcile that does not parse gets no reply, like one that cannot be answered.
        Err(e) if q.key_expr().as_str() == proto::coord_key(CoordEndpoint::Reconcile) => {
            tracing::warn!("reconcile refused: {e}");
            None
        }
        Err(e) => Some(api::<()>(Err(e))),
    };
    if let Some(bytes) = body {
        reply(core, q, bytes).await;
    }
}

/// Applies a request that changes the fleet as `operator` (already authenticated), and records it in the
/// audit trail with its outcome (a refusal with its reason).
pub(crate) async fn act(
    core: &Core,
    session: &zenoh::Session,
    r: Request,
    operator: &str,
    action: &'static str,
    detail: String,
) -> Option<Vec<u8>> {
    tracing::info!(operator, action, "operator {operator}: {action} {detail}");
    let reply = r.apply(core, session, Some(operator)).await;
    let outcome = match reply.as_deref().map(serde_json::from_slice::<ApiReply<serde_json::Value>>) {
        Some(Ok(ApiReply::Err { error, .. })) => format!("{detail}: refused: {error}"),
        _ => detail,
    };
    if let Err(e) = lock(&core.store).record_audit(operator, action, &outcome, now_ms()) {
        tracing::warn!(operator, action, "audit entry not recorded: {e}");
    }
    reply
}

/// The API's reply envelope around a handler's answer.
fn api<T: serde::Serialize>(r: Result<T, CoordError>) -> Vec<u8> {
    let reply = match r {
        Ok(body) => ApiReply::Ok { proto: PROTO_VERSION, body },
        Err(e) => ApiReply::Err { proto: PROTO_VERSION, error: e.to_string() },
    };
    serde_json::to_vec(&reply).unwrap_or_default()
}

/// Replies to a query, sealed for it (bound to the query's own seal, when it has one); a failed reply is
/// the asker's timeout, logged at debug.
pub(crate) async fn reply(core: &Core, q: &zenoh::query::Query, bytes: Vec<u8>) {
    let key = q.key_expr().as_str();
    let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let request_seq = q
        .attachment()
        .and_then(|a| proto::unseal(Some(&a.to_bytes()), proto::SealContext::Query(key), &payload).ok())
        .map_or(0, |s| s.seq);
    reply_sealed(core, q, request_seq, bytes).await;
}

/// [`reply`] to a query whose seal was checked already (`request_seq`: its sequence number, 0 unsealed).
pub(crate) async fn reply_sealed(core: &Core, q: &zenoh::query::Query, request_seq: u64, bytes: Vec<u8>) {
    let key = q.key_expr().as_str();
    let (seal, _) = core.auth.seal(proto::SealContext::Reply { key, request_seq }, &bytes);
    if let Err(e) =
        q.reply(q.key_expr().clone(), bytes).encoding(Encoding::APPLICATION_JSON).attachment(seal).await
    {
        tracing::debug!("reply failed: {e}");
    }
}
