//! Who is at the dashboard: an enrolled operator holding a token whose SHA-256 digest the settings give
//! (`[http.operator_tokens]`, so the settings file holds no secret). The login page posts the token once;
//! the dashboard answers with an `HttpOnly`, `SameSite=Strict` session cookie carrying it, and every later
//! request (or a script's `Authorization: Bearer TOKEN`) is checked against the digests and the store's
//! enrolled operators, so revoking an operator (`swab-coordinator operators revoke`) ends their dashboard
//! access at once.

use std::sync::Arc;

use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::Form;
use sha2::{Digest, Sha256};

use super::Web;
use crate::core::lock;

/// The session cookie's name.
pub(super) const COOKIE: &str = "swab_session";
/// Longest token accepted (a generated token is 64 hex characters).
const MAX_TOKEN_LEN: usize = 256;

/// An operator who may log in, and the SHA-256 digest of their token.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OperatorToken {
    pub operator: String,
    pub sha256: [u8; 32],
}

/// The SHA-256 digest of `token`, as the settings give it.
pub fn token_digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// The logged-in operator of a request.
#[derive(Debug, Clone)]
pub(crate) struct Operator(pub String);

fn presented(headers: &HeaderMap) -> Option<String> {
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::to_string);
    let cookie = || {
        headers.get_all(header::COOKIE).iter().filter_map(|v| v.to_str().ok()).find_map(|v| {
            v.split(';')
                .filter_map(|c| c.trim().split_once('='))
                .find(|(k, _)| *k == COOKIE)
                .map(|(_, t)| t.to_string())
        })
    };
    bearer.or_else(cookie).filter(|t| !t.is_empty() && t.len() <= MAX_TOKEN_LEN)
}

/// The enrolled operator `token` belongs to, if any.
fn operator_of(web: &Web, token: &str) -> Option<String> {
    let digest = token_digest(token);
    let name = web.operators.iter().find(|o| o.sha256 == digest)?.operator.clone();
    let enrolled = lock(&web.core.store).operators().ok()?.into_iter().any(|o| o.name == name);
    enrolled.then_some(name)
}

/// Refused: a page request goes to the login, a call gets 401 with the reason.
pub(crate) struct NotLoggedIn {
    page: bool,
}

impl IntoResponse for NotLoggedIn {
    fn into_response(self) -> Response {
        if self.page {
            Redirect::to("/login").into_response()
        } else {
            (
                StatusCode::UNAUTHORIZED,
                "log in first: the dashboard needs an enrolled operator's token (the session cookie from \
                 /login, or Authorization: Bearer TOKEN)",
            )
                .into_response()
        }
    }
}

impl FromRequestParts<Arc<Web>> for Operator {
    type Rejection = NotLoggedIn;
    async fn from_request_parts(parts: &mut Parts, web: &Arc<Web>) -> Result<Self, NotLoggedIn> {
        let page = !parts.uri.path().starts_with("/api/");
        presented(&parts.headers).and_then(|t| operator_of(web, &t)).map(Operator).ok_or(NotLoggedIn { page })
    }
}

pub(super) async fn login_page() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], include_str!("assets/login.html"))
}

#[derive(serde::Deserialize)]
pub(super) struct LoginForm {
    token: String,
}

/// Checks the token and sets the session cookie; a wrong token is logged (without the token) and refused.
pub(super) async fn login(State(web): State<Arc<Web>>, Form(form): Form<LoginForm>) -> Response {
    let token = form.token.trim();
    let well_formed = token.len() <= MAX_TOKEN_LEN && token.chars().all(|c| c.is_ascii_graphic() && c != ';');
    let operator = if well_formed { operator_of(&web, token) } else { None };
    match operator {
        Some(name) => {
            tracing::info!(operator = %name, "dashboard login");
            let cookie = format!("{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/");
            ([(header::SET_COOKIE, cookie)], Redirect::to("/")).into_response()
        }
        None => {
            tracing::warn!("dashboard login refused: the token is no enrolled operator's");
            (StatusCode::UNAUTHORIZED, "this token is no enrolled operator's: log in again with your token")
                .into_response()
        }
    }
}

/// Ends the session (clears the cookie).
pub(super) async fn logout() -> Response {
    let cookie = format!("{COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0");
    ([(header::SET_COOKIE, cookie)], Redirect::to("/login")).into_response()
}
