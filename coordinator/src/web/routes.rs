//! The dashboard's routes: the page, the JSON API (the `swabctl` API's own handlers, answered in the same
//! `ApiReply` envelope), and the manager's dispatch and cancel, applied as the logged-in operator through
//! the API's audited path ([`crate::api::act`]).

use std::collections::BTreeMap;
use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    self, ApiReply, DispatchRoundRequest, PlantSelection, RoundCommand, RoundCommandRequest, Site,
    SiteSelection, StoredResult, PROTO_VERSION,
};

use super::login::{self, Operator};
use super::{live, Web};
use crate::api::{act, Request};
use crate::core::lock;
use crate::CoordError;

/// At most this many results per site in `/api/sites` (the newest).
const SITE_HISTORY: usize = 20;
/// Longest cancellation reason accepted.
const MAX_REASON_LEN: usize = 500;

pub(super) fn router(web: Arc<Web>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/app.js", get(script))
        .route("/login", get(login::login_page).post(login::login))
        .route("/logout", post(login::logout))
        .route("/api/status", get(status))
        .route("/api/rounds", get(rounds).post(dispatch))
        .route("/api/rounds/{id}", get(round))
        .route("/api/rounds/{id}/cancel", post(cancel))
        .route("/api/sites", get(sites))
        .route("/api/samples/{id}", get(sample))
        .route("/api/events", get(live::events))
        .with_state(web)
}

/// Escapes text for HTML.
fn esc(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// The page, with a summary of the fleet and the rounds rendered here (readable without the script; the
/// script then fills the tables).
async fn page(State(web): State<Arc<Web>>, _: Operator) -> Response {
    let html = include_str!("assets/index.html").replace("<!--SUMMARY-->", &summary(&web));
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], html).into_response()
}

/// The fleet and the rounds in a line, for the page.
fn summary(web: &Web) -> String {
    let rendered = || -> Result<String, CoordError> {
        let store = lock(&web.core.store);
        let cells: Vec<String> = store
            .cells()?
            .iter()
            .map(|c| {
                format!("{}/{} ({})", esc(&c.plant), esc(&c.cell), if c.live { "live" } else { "offline" })
            })
            .collect();
        let rounds: Vec<String> = store
            .round_views(None)?
            .iter()
            .take(20)
            .map(|r| format!("{} ({} tasks)", esc(&r.round_id), r.tasks))
            .collect();
        Ok(format!(
            "<p id=\"summary\">Cells: {}. Rounds: {}.</p>",
            if cells.is_empty() { "none".into() } else { cells.join(", ") },
            if rounds.is_empty() { "none".into() } else { rounds.join(", ") }
        ))
    };
    rendered().unwrap_or_else(|e| format!("<p id=\"summary\" class=\"err\">{}</p>", esc(&e.to_string())))
}

async fn script(_: Operator) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "text/javascript; charset=utf-8")], include_str!("assets/app.js"))
}

/// An `ApiReply` body as the HTTP answer: 200, or 400 when the handler refused.
fn json_reply(bytes: Option<Vec<u8>>) -> Response {
    let bytes = bytes.unwrap_or_default();
    let refused = matches!(
        serde_json::from_slice::<ApiReply<serde_json::Value>>(&bytes),
        Ok(ApiReply::Err { .. }) | Err(_)
    );
    let code = if refused { StatusCode::BAD_REQUEST } else { StatusCode::OK };
    (code, [(header::CONTENT_TYPE, "application/json")], bytes).into_response()
}

fn ok<T: Serialize>(body: T) -> Response {
    Json(ApiReply::Ok { proto: PROTO_VERSION, body }).into_response()
}

fn refused(code: StatusCode, e: impl std::fmt::Display) -> Response {
    (code, Json(ApiReply::<()>::Err { proto: PROTO_VERSION, error: e.to_string() })).into_response()
}

/// Answers a read through the API's own handler.
async fn read(web: &Web, r: Request) -> Response {
    json_reply(r.apply(&web.core, &web.session, None).await)
}

async fn status(State(web): State<Arc<Web>>, _: Operator) -> Response {
    read(&web, Request::Status).await
}

async fn rounds(State(web): State<Arc<Web>>, _: Operator) -> Response {
    read(&web, Request::Rounds(RoundCommandRequest { proto: PROTO_VERSION, command: RoundCommand::List }))
        .await
}

/// One task of a round, with its latest attempt's cell and result.
#[derive(Debug, Serialize)]
struct TaskLine {
    task_id: String,
    plant: String,
    site_id: String,
    state: String,
    attempts: u32,
    cell: Option<String>,
    result: Option<StoredResult>,
}

#[derive(Debug, Serialize)]
struct RoundDetail {
    round: swab_common::proto::RoundView,
    tasks: Vec<TaskLine>,
}

async fn round(State(web): State<Arc<Web>>, _: Operator, Path(id): Path<String>) -> Response {
    if let Err(e) = proto::validate_id("round id", &id) {
        return refused(StatusCode::BAD_REQUEST, e);
    }
    match round_detail(&web, &id) {
        Ok(d) => ok(d),
        Err(e @ CoordError::Store(crate::StoreError::NotFound(_))) => refused(StatusCode::NOT_FOUND, e),
        Err(e) => refused(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

fn round_detail(web: &Web, id: &str) -> Result<RoundDetail, CoordError> {
    let store = lock(&web.core.store);
    let round = store.round_views(Some(id))?.remove(0);
    let mut results: BTreeMap<String, StoredResult> = BTreeMap::new();
    for r in store.results(Some(id))? {
        let newer = results.get(&r.report.task_id).is_none_or(|o| o.report.attempt <= r.report.attempt);
        if newer {
            results.insert(r.report.task_id.clone(), r);
        }
    }
    let tasks = store
        .round_tasks(id)?
        .into_iter()
        .map(|t| TaskLine {
            result: results.remove(&t.task_id),
            task_id: t.task_id,
            plant: t.plant,
            site_id: t.site_id,
            state: t.state,
            attempts: t.attempts,
            cell: t.cell,
        })
        .collect();
    Ok(RoundDetail { round, tasks })
}

/// A site and its latest results (newest first).
#[derive(Debug, Serialize)]
struct SiteHistory {
    plant: String,
    site: Site,
    results: Vec<StoredResult>,
}

async fn sites(State(web): State<Arc<Web>>, _: Operator) -> Response {
    match site_histories(&web) {
        Ok(l) => ok(l),
        Err(e) => refused(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

fn site_histories(web: &Web) -> Result<Vec<SiteHistory>, CoordError> {
    let store = lock(&web.core.store);
    let mut by_site: BTreeMap<(String, String), Vec<StoredResult>> = BTreeMap::new();
    for r in store.results(None)? {
        by_site.entry((r.report.plant.clone(), r.report.site_id.clone())).or_default().push(r);
    }
    let mut out = Vec::new();
    for plant in store.plants()? {
        for site in store.sites(&plant, None)? {
            let mut results = by_site.remove(&(plant.clone(), site.id.clone())).unwrap_or_default();
            results.sort_by_key(|r| std::cmp::Reverse(r.received_at_ms));
            results.truncate(SITE_HISTORY);
            out.push(SiteHistory { plant: plant.clone(), site, results });
        }
    }
    Ok(out)
}

/// `/api/samples/{id}`: the stored results (every attempt) of the sample `id`.
async fn sample(State(web): State<Arc<Web>>, _: Operator, Path(id): Path<String>) -> Response {
    if let Err(e) = proto::validate_id("sample id", &id) {
        return refused(StatusCode::BAD_REQUEST, e);
    }
    let found = lock(&web.core.store).results(None).map(|all| {
        all.into_iter().filter(|r| r.report.sample_id == id || r.report.task_id == id).collect::<Vec<_>>()
    });
    match found {
        Ok(v) if v.is_empty() => refused(StatusCode::NOT_FOUND, format!("no sample {id}")),
        Ok(v) => ok(v),
        Err(e) => refused(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

/// The dashboard's dispatch form: every site (or one zone) of the chosen plants.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DispatchForm {
    round_id: Option<String>,
    plants: Vec<String>,
    tool_type: String,
    target_force_n: f64,
    /// Hygienic zone 1-4; every site when absent.
    zone: Option<u8>,
}

impl DispatchForm {
    fn request(self) -> Result<DispatchRoundRequest, String> {
        if let Some(id) = &self.round_id {
            proto::validate_id("round_id", id).map_err(|e| e.to_string())?;
        }
        if self.plants.is_empty() || self.plants.len() > 64 {
            return Err(format!("choose 1 to 64 plants ({} given)", self.plants.len()));
        }
        for p in &self.plants {
            proto::validate_id("plants[]", p).map_err(|e| e.to_string())?;
        }
        proto::validate_id("tool_type", &self.tool_type).map_err(|e| e.to_string())?;
        if let Some(z) = self.zone.filter(|z| !(1..=4).contains(z)) {
            return Err(format!("zone {z} is not a hygienic zone 1-4"));
        }
        let selection = match self.zone {
            Some(zone) => SiteSelection::Zone { zone },
            None => SiteSelection::All,
        };
        Ok(DispatchRoundRequest {
            proto: PROTO_VERSION,
            round_id: self.round_id,
            plants: self
                .plants
                .into_iter()
                .map(|plant| PlantSelection { plant, selection: selection.clone() })
                .collect(),
            tool_type: self.tool_type,
            // The force range is checked by the dispatch handler against [dispatch]'s limits.
            target_force_n: self.target_force_n,
            plan: ZigzagSpec::pulling(),
            min_bundle_version: None,
        })
    }
}

/// Applies a command as the logged-in operator, audited like `swabctl`'s.
async fn as_operator(web: &Web, operator: &str, r: Request) -> Response {
    let Some((action, detail)) = r.action() else {
        return refused(StatusCode::BAD_REQUEST, "not a command");
    };
    json_reply(act(&web.core, &web.session, r, operator, action, detail).await)
}

async fn dispatch(
    State(web): State<Arc<Web>>,
    Operator(op): Operator,
    body: Result<Json<DispatchForm>, axum::extract::rejection::JsonRejection>,
) -> Response {
    let form = match body {
        Ok(Json(f)) => f,
        Err(e) => return refused(StatusCode::BAD_REQUEST, format!("dispatch: {e}")),
    };
    match form.request() {
        Ok(req) => as_operator(&web, &op, Request::Dispatch(req)).await,
        Err(why) => {
            refused(StatusCode::BAD_REQUEST, format!("dispatch refused, nothing was dispatched: {why}"))
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CancelForm {
    reason: String,
}

async fn cancel(
    State(web): State<Arc<Web>>,
    Operator(op): Operator,
    Path(id): Path<String>,
    body: Result<Json<CancelForm>, axum::extract::rejection::JsonRejection>,
) -> Response {
    let reason = match body {
        Ok(Json(f)) => f.reason.trim().to_string(),
        Err(e) => return refused(StatusCode::BAD_REQUEST, format!("cancel: {e}")),
    };
    if let Err(e) = proto::validate_id("round id", &id) {
        return refused(StatusCode::BAD_REQUEST, e);
    }
    if reason.is_empty() || reason.len() > MAX_REASON_LEN {
        return refused(
            StatusCode::BAD_REQUEST,
            format!("give a reason of 1 to {MAX_REASON_LEN} characters for cancelling round {id}"),
        );
    }
    let command = RoundCommand::Cancel { round_id: id, reason };
    as_operator(&web, &op, Request::Rounds(RoundCommandRequest { proto: PROTO_VERSION, command })).await
}
