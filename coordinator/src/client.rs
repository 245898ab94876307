//! The coordinator's API as a client sees it (`swabctl`, the demo, tests): queries on `swab/_coord/*`.

use std::time::Duration;

use swab_common::bundle::SignedBundle;
use swab_common::proto::{
    self, ApiReply, BundleCommand, BundleCommandReply, BundleCommandRequest, CoordEndpoint,
    DispatchRoundReply, DispatchRoundRequest, FleetStatus, ResultsQuery, ResultsReply, RetryReply, RetryRequest,
    PROTO_VERSION,
};

/// What went wrong with a call.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("query {key}: {detail}")]
    Zenoh { key: String, detail: String },
    #[error("no coordinator answered on {key} (is it running and reachable?)")]
    NoReply { key: String },
    #[error("unreadable reply on {key}: {detail}")]
    BadReply { key: String, detail: String },
    #[error("coordinator refused: {0}")]
    Refused(String),
}

/// A client of the coordinator's API on a Zenoh session.
#[derive(Clone)]
pub struct ApiClient {
    session: zenoh::Session,
    timeout: Duration,
}

impl ApiClient {
    pub fn new(session: zenoh::Session, timeout: Duration) -> Self {
        Self { session, timeout }
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    async fn call<T: serde::de::DeserializeOwned>(
        &self,
        endpoint: CoordEndpoint,
        payload: Vec<u8>,
    ) -> Result<T, ClientError> {
        let key = proto::coord_key(endpoint);
        let replies = self
            .session
            .get(&key)
            .payload(payload)
            .timeout(self.timeout)
            .await
            .map_err(|e| ClientError::Zenoh { key: key.clone(), detail: e.to_string() })?;
        while let Ok(r) = replies.recv_async().await {
            if let Ok(sample) = r.result() {
                return match serde_json::from_slice::<ApiReply<T>>(&sample.payload().to_bytes()) {
                    Ok(ApiReply::Ok { body, .. }) => Ok(body),
                    Ok(ApiReply::Err { error, .. }) => Err(ClientError::Refused(error)),
                    Err(e) => Err(ClientError::BadReply { key, detail: e.to_string() }),
                };
            }
        }
        Err(ClientError::NoReply { key })
    }

    pub async fn dispatch(&self, req: &DispatchRoundRequest) -> Result<DispatchRoundReply, ClientError> {
        self.call(CoordEndpoint::Dispatch, proto::encode(req)).await
    }

    pub async fn status(&self) -> Result<FleetStatus, ClientError> {
        self.call(CoordEndpoint::Status, Vec::new()).await
    }

    pub async fn results(&self, round: Option<&str>) -> Result<ResultsReply, ClientError> {
        let q = ResultsQuery { proto: PROTO_VERSION, round_id: round.map(String::from) };
        self.call(CoordEndpoint::Results, proto::encode(&q)).await
    }

    pub async fn bundles(&self, command: BundleCommand) -> Result<BundleCommandReply, ClientError> {
        let req = BundleCommandRequest { proto: PROTO_VERSION, command };
        self.call(CoordEndpoint::Bundles, proto::encode(&req)).await
    }

    /// Retries incomplete tasks (named, or every incomplete task of `round`) as new attempts.
    pub async fn retry(&self, round: Option<&str>, task_ids: &[String]) -> Result<RetryReply, ClientError> {
        let req = RetryRequest { proto: PROTO_VERSION, round_id: round.map(String::from), task_ids: task_ids.to_vec() };
        self.call(CoordEndpoint::Retry, proto::encode(&req)).await
    }

    /// Publishes a signed bundle and makes it current.
    pub async fn roll_out(&self, b: &SignedBundle) -> Result<BundleCommandReply, ClientError> {
        let envelope = serde_json::to_value(b).map_err(|e| ClientError::Refused(e.to_string()))?;
        self.bundles(BundleCommand::Publish { envelope }).await?;
        self.bundles(BundleCommand::Promote {
            tool_type: b.manifest.tool_type.clone(),
            version: b.manifest.version,
        })
        .await
    }
}
