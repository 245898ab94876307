//! The coordinator's API as a client sees it (`swabctl`, the demo, tests): queries on `swab/_coord/*`;
//! and [`RecordingFetcher`], which fetches swab recordings from the agents in bounded chunks.

use std::path::{Path, PathBuf};
use std::time::Duration;

use swab_common::bundle::SignedBundle;
use swab_common::proto::{
    self, ApiReply, BundleCommand, BundleCommandReply, BundleCommandRequest, CoordEndpoint,
    DispatchRoundReply, DispatchRoundRequest, FleetStatus, RecordingChunk, RecordingInfo, RecordingPart,
    RecordingQuery, RecordingRefusal, RecordingRefusalReason, ReportQuery, ReportRequest, ResultsQuery,
    ResultsReply, RetryReply, RetryRequest, RoundCommand, RoundCommandReply, RoundCommandRequest, RoundData,
    SampleCommand, SampleCommandReply, SampleCommandRequest, Sha256Stream, SitesQuery, SitesReply,
    TaskLocation, PROTO_VERSION, RECORDING_CHUNK_MAX,
};
use zenoh::bytes::Encoding;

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

/// A client of the coordinator's API on a Zenoh session. Commands that change the fleet (dispatch, retry,
/// bundle publish, promote and rollback, lab results) are obeyed only when sealed by an enrolled operator's key
/// ([`ApiClient::with_operator`]); reads need no key.
#[derive(Clone)]
pub struct ApiClient {
    session: zenoh::Session,
    timeout: Duration,
    operator: Option<std::sync::Arc<proto::Sealer>>,
}

impl ApiClient {
    pub fn new(session: zenoh::Session, timeout: Duration) -> Self {
        Self { session, timeout, operator: None }
    }

    /// Seals every query with the operator's key.
    pub fn with_operator(mut self, key: ed25519_dalek::SigningKey) -> Self {
        self.operator = Some(std::sync::Arc::new(proto::Sealer::new(key)));
        self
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
        let mut query = self.session.get(&key).timeout(self.timeout);
        if let Some(s) = &self.operator {
            let now_ms = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_millis() as u64)
                .unwrap_or(0);
            query = query.attachment(s.seal(proto::SealContext::Query(&key), &payload, now_ms).0);
        }
        let replies = query
            .payload(payload)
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

    /// Clears a cell's latched fault (an operator's act, with a reason, recorded in the audit trail).
    pub async fn clear_fault(
        &self,
        plant: &str,
        cell: &str,
        reason: &str,
    ) -> Result<proto::ClearFaultReply, ClientError> {
        let req = proto::ClearFaultRequest {
            proto: PROTO_VERSION,
            plant: plant.into(),
            cell: cell.into(),
            reason: reason.into(),
        };
        self.call(CoordEndpoint::ClearFault, proto::encode(&req)).await
    }

    /// Retries incomplete tasks (named, or every incomplete task of `round`) as new attempts.
    pub async fn retry(&self, round: Option<&str>, task_ids: &[String]) -> Result<RetryReply, ClientError> {
        let req = RetryRequest {
            proto: PROTO_VERSION,
            round_id: round.map(String::from),
            task_ids: task_ids.to_vec(),
        };
        self.call(CoordEndpoint::Retry, proto::encode(&req)).await
    }

    /// Lists, shows or cancels rounds.
    pub async fn rounds(&self, command: RoundCommand) -> Result<RoundCommandReply, ClientError> {
        let req = RoundCommandRequest { proto: PROTO_VERSION, command };
        self.call(CoordEndpoint::Rounds, proto::encode(&req)).await
    }

    /// Sample records: show one, list a round's, enter a lab result (needs the operator's key; audited),
    /// or propose the follow-up round of a positive.
    pub async fn samples(&self, command: SampleCommand) -> Result<SampleCommandReply, ClientError> {
        let req = SampleCommandRequest { proto: PROTO_VERSION, command };
        self.call(CoordEndpoint::Samples, proto::encode(&req)).await
    }

    /// Sites of `plant` (or all) in `zone` (or all), each with its `last` newest samples and their trend.
    pub async fn sites(
        &self,
        plant: Option<&str>,
        zone: Option<u8>,
        last: usize,
    ) -> Result<SitesReply, ClientError> {
        let q = SitesQuery { proto: PROTO_VERSION, plant: plant.map(String::from), zone, last };
        self.call(CoordEndpoint::Sites, proto::encode(&q)).await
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

    /// A round's tasks, sites and results (`swab/_coord/report`, served by [`crate::report::serve`]).
    pub async fn round_data(&self, round_id: &str) -> Result<RoundData, ClientError> {
        let q =
            ReportRequest { proto: PROTO_VERSION, query: ReportQuery::Round { round_id: round_id.into() } };
        self.call(CoordEndpoint::Report, proto::encode(&q)).await
    }

    /// Where a task ran (`swab/_coord/report`).
    pub async fn task_location(&self, task_id: &str) -> Result<TaskLocation, ClientError> {
        let q = ReportRequest { proto: PROTO_VERSION, query: ReportQuery::Task { task_id: task_id.into() } };
        self.call(CoordEndpoint::Report, proto::encode(&q)).await
    }
}

/// Why a recording could not be fetched.
#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    #[error("unknown task {task_id}: {detail}")]
    UnknownTask { task_id: String, detail: String },
    #[error("the agent of {plant}/{cell} is offline: no reply on {key} within {timeout_ms} ms")]
    AgentOffline { plant: String, cell: String, key: String, timeout_ms: u128 },
    #[error("no agent answered for task {task_id} on {key} (task not run yet, or its cell offline)")]
    NoAgent { task_id: String, key: String },
    #[error("no recording of task {task_id} on {where_}")]
    Missing { task_id: String, where_: String },
    #[error(
        "task {task_id} is being swabbed on {plant}/{cell}: its recording is not finished; try again later"
    )]
    InProgress { task_id: String, plant: String, cell: String },
    #[error("the recording of task {task_id} from {plant}/{cell} is damaged: {detail}")]
    Damaged { task_id: String, plant: String, cell: String, detail: String },
    #[error("{plant}/{cell} refused the recording of task {task_id}: {reason}")]
    Refused { task_id: String, plant: String, cell: String, reason: RecordingRefusalReason },
    #[error("query {key}: {detail}")]
    Zenoh { key: String, detail: String },
    #[error("unreadable reply on {key}: {detail}")]
    BadReply { key: String, detail: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("invalid task id: {0}")]
    BadTask(String),
    #[error("chunk length {0} is outside 1..={RECORDING_CHUNK_MAX}")]
    BadChunkLen(u32),
}

/// A recording fetched and checked: byte count and sha256 as the agent announced them, and whether the
/// reader found it cut short (a swab interrupted mid-way; it reads up to the cut).
#[derive(Debug, Clone, PartialEq)]
pub struct FetchedRecording {
    pub plant: String,
    pub cell: String,
    pub task_id: String,
    pub path: PathBuf,
    pub size: u64,
    pub sha256: String,
    pub truncated: bool,
    /// Replies it took.
    pub chunks: u64,
}

/// Fetches swab recordings from the agents (`swab/<plant>/<cell>/recordings/<task>`), chunk by chunk.
#[derive(Clone)]
pub struct RecordingFetcher {
    session: zenoh::Session,
    timeout: Duration,
    chunk_len: u32,
}

impl RecordingFetcher {
    /// A fetcher asking for [`RECORDING_CHUNK_MAX`]-byte chunks, each reply awaited at most `timeout`.
    pub fn new(session: zenoh::Session, timeout: Duration) -> Self {
        Self { session, timeout, chunk_len: RECORDING_CHUNK_MAX }
    }

    /// Smaller chunks (tests, slow links).
    pub fn with_chunk_len(mut self, len: u32) -> Result<Self, FetchError> {
        if len == 0 || len > RECORDING_CHUNK_MAX {
            return Err(FetchError::BadChunkLen(len));
        }
        self.chunk_len = len;
        Ok(self)
    }

    /// Sends `part` as a recording query on `key`; `consolidation` None keeps every cell's answer (a
    /// wildcard key reaches several agents).
    async fn ask(
        &self,
        key: &str,
        part: RecordingPart,
        consolidation: zenoh::query::ConsolidationMode,
    ) -> Result<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>, FetchError> {
        let q = RecordingQuery { proto: PROTO_VERSION, part };
        self.session
            .get(key)
            .payload(proto::encode(&q))
            .encoding(Encoding::APPLICATION_JSON)
            .consolidation(consolidation)
            .timeout(self.timeout)
            .await
            .map_err(|e| FetchError::Zenoh { key: key.into(), detail: e.to_string() })
    }

    /// Every answer to an info query on `key`: the infos and the refusals.
    async fn infos(&self, key: &str) -> Result<(Vec<RecordingInfo>, Vec<RecordingRefusal>), FetchError> {
        let replies = self.ask(key, RecordingPart::Info, zenoh::query::ConsolidationMode::None).await?;
        let (mut infos, mut refusals) = (Vec::new(), Vec::new());
        while let Ok(r) = replies.recv_async().await {
            match r.result() {
                Ok(sample) => match proto::decode::<RecordingInfo>(&sample.payload().to_bytes()) {
                    Ok(i) => infos.push(i),
                    Err(e) => return Err(FetchError::BadReply { key: key.into(), detail: e.to_string() }),
                },
                Err(err) => match proto::decode::<RecordingRefusal>(&err.payload().to_bytes()) {
                    Ok(r) => refusals.push(r),
                    // Zenoh's own errors (e.g. a timeout) arrive as error replies without our payload.
                    Err(_) => tracing::debug!("error reply on {key}: {:?}", err.payload().try_to_string()),
                },
            }
        }
        Ok((infos, refusals))
    }

    fn refusal_error(r: RecordingRefusal) -> FetchError {
        match r.reason {
            RecordingRefusalReason::NotFound => {
                FetchError::Missing { task_id: r.task_id, where_: format!("{}/{}", r.plant, r.cell) }
            }
            RecordingRefusalReason::InProgress => {
                FetchError::InProgress { task_id: r.task_id, plant: r.plant, cell: r.cell }
            }
            reason => FetchError::Refused { task_id: r.task_id, plant: r.plant, cell: r.cell, reason },
        }
    }

    /// The recording's size and digest on one cell.
    pub async fn info(&self, plant: &str, cell: &str, task_id: &str) -> Result<RecordingInfo, FetchError> {
        proto::validate_id("task_id", task_id).map_err(|e| FetchError::BadTask(e.to_string()))?;
        let key = proto::recording_key(plant, cell, task_id);
        let (mut infos, mut refusals) = self.infos(&key).await?;
        if let Some(i) = infos.pop() {
            return Ok(i);
        }
        match refusals.pop() {
            Some(r) => Err(Self::refusal_error(r)),
            None => Err(FetchError::AgentOffline {
                plant: plant.into(),
                cell: cell.into(),
                key,
                timeout_ms: self.timeout.as_millis(),
            }),
        }
    }

    /// The newest recording of a task on any cell of `plant` (any plant when `None`).
    pub async fn find(&self, plant: Option<&str>, task_id: &str) -> Result<RecordingInfo, FetchError> {
        proto::validate_id("task_id", task_id).map_err(|e| FetchError::BadTask(e.to_string()))?;
        let key = proto::find_recording_key(plant, task_id);
        let (infos, refusals) = self.infos(&key).await?;
        if let Some(i) = infos.into_iter().max_by_key(|i| i.modified_unix_ms) {
            return Ok(i);
        }
        // A refusal other than "not here" (in progress, unreadable) says more than the rest.
        if let Some(r) = refusals.iter().find(|r| r.reason != RecordingRefusalReason::NotFound) {
            return Err(Self::refusal_error(r.clone()));
        }
        if refusals.is_empty() {
            return Err(FetchError::NoAgent { task_id: task_id.into(), key });
        }
        let mut cells: Vec<String> = refusals.iter().map(|r| format!("{}/{}", r.plant, r.cell)).collect();
        cells.sort();
        Err(FetchError::Missing {
            task_id: task_id.into(),
            where_: format!("any cell ({})", cells.join(", ")),
        })
    }

    /// Downloads the recording `info` describes into `out` (through `<out>.part`, renamed once the sha256
    /// matches), reporting (bytes done, total) to `progress`, then opens it with the recording reader.
    /// A digest mismatch deletes the partial file; a file the reader cannot open is kept and reported.
    pub async fn download(
        &self,
        info: &RecordingInfo,
        out: &Path,
        progress: &mut (dyn FnMut(u64, u64) + Send),
    ) -> Result<FetchedRecording, FetchError> {
        let damaged = |detail: String| FetchError::Damaged {
            task_id: info.task_id.clone(),
            plant: info.plant.clone(),
            cell: info.cell.clone(),
            detail,
        };
        if info.size == 0 {
            return Err(damaged("the agent's file is empty".into()));
        }
        let key = proto::recording_key(&info.plant, &info.cell, &info.task_id);
        let part = out.with_extension("mcap.part");
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| FetchError::Io { path, source }
        };
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io(dir))?;
        }
        let mut file = std::fs::File::create(&part).map_err(io(&part))?;
        let mut hash = Sha256Stream::new();
        let (mut offset, mut chunks) = (0u64, 0u64);
        let len = self.chunk_len.min(info.chunk_max);
        progress(0, info.size);
        let fetched = async {
            while offset < info.size {
                let (header, bytes) = self.chunk(info, &key, offset, len).await?;
                if header.size != info.size || header.offset != offset || bytes.len() != header.len as usize {
                    return Err(damaged(format!(
                        "the file changed while it was fetched (chunk at {offset}: {} of {} bytes, file now {} bytes); fetch again",
                        bytes.len(),
                        header.len,
                        header.size
                    )));
                }
                if bytes.is_empty() {
                    return Err(damaged(format!("empty chunk at offset {offset}")));
                }
                std::io::Write::write_all(&mut file, &bytes).map_err(io(&part))?;
                hash.update(&bytes);
                offset += bytes.len() as u64;
                chunks += 1;
                progress(offset, info.size);
            }
            std::io::Write::flush(&mut file).map_err(io(&part))?;
            Ok(())
        }
        .await;
        drop(file);
        if let Err(e) = fetched {
            let _ = std::fs::remove_file(&part);
            return Err(e);
        }
        let sha256 = hash.finish_hex();
        if sha256 != info.sha256 {
            let _ = std::fs::remove_file(&part);
            return Err(damaged(format!(
                "sha256 of the {} bytes received is {sha256}, the agent announced {}; fetch again",
                info.size, info.sha256
            )));
        }
        std::fs::rename(&part, out).map_err(io(out))?;
        let truncated = match swab_host::recording::Recording::open(out) {
            Ok(r) => r.truncated,
            Err(e) => {
                return Err(damaged(format!(
                    "received intact (sha256 matches) but the agent's file does not open as a recording: {e}; kept at {}",
                    out.display()
                )))
            }
        };
        Ok(FetchedRecording {
            plant: info.plant.clone(),
            cell: info.cell.clone(),
            task_id: info.task_id.clone(),
            path: out.to_path_buf(),
            size: info.size,
            sha256,
            truncated,
            chunks,
        })
    }

    async fn chunk(
        &self,
        info: &RecordingInfo,
        key: &str,
        offset: u64,
        len: u32,
    ) -> Result<(RecordingChunk, Vec<u8>), FetchError> {
        let part = RecordingPart::Chunk { offset, len };
        let replies = self.ask(key, part, zenoh::query::ConsolidationMode::Auto).await?;
        let bad = |detail: String| FetchError::BadReply { key: key.into(), detail };
        while let Ok(r) = replies.recv_async().await {
            match r.result() {
                Ok(sample) => {
                    let header = sample
                        .attachment()
                        .ok_or_else(|| bad("a chunk reply without its header attachment".into()))?;
                    let header = proto::decode::<RecordingChunk>(&header.to_bytes())
                        .map_err(|e| bad(e.to_string()))?;
                    return Ok((header, sample.payload().to_bytes().into_owned()));
                }
                Err(err) => {
                    if let Ok(r) = proto::decode::<RecordingRefusal>(&err.payload().to_bytes()) {
                        return Err(Self::refusal_error(r));
                    }
                }
            }
        }
        Err(FetchError::AgentOffline {
            plant: info.plant.clone(),
            cell: info.cell.clone(),
            key: key.into(),
            timeout_ms: self.timeout.as_millis(),
        })
    }

    /// `swabctl recordings get TASK`: asks the coordinator where the task ran (its current result's
    /// cell), fetches the recording from that cell's agent into `out` and checks it. When the task has
    /// no result yet, any cell of its plant that has a recording serves it; when the coordinator does not
    /// answer, any cell of any plant.
    pub async fn fetch_task(
        &self,
        api: &ApiClient,
        task_id: &str,
        out: &Path,
        progress: &mut (dyn FnMut(u64, u64) + Send),
    ) -> Result<FetchedRecording, FetchError> {
        proto::validate_id("task_id", task_id).map_err(|e| FetchError::BadTask(e.to_string()))?;
        let info = match api.task_location(task_id).await {
            Ok(loc) => match crate::report::current_result(&loc.results, task_id) {
                Some(r) => self.info(&r.report.plant, &r.report.cell, task_id).await?,
                None => self.find(Some(&loc.task.plant), task_id).await?,
            },
            Err(ClientError::Refused(detail)) => {
                return Err(FetchError::UnknownTask { task_id: task_id.into(), detail })
            }
            Err(e) => {
                tracing::warn!("the coordinator cannot locate task {task_id} ({e}); asking every cell");
                self.find(None, task_id).await?
            }
        };
        self.download(&info, out, progress).await
    }
}
