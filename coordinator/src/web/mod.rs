//! The plant manager's dashboard, served by the coordinator over HTTP (axum): a static page and its script
//! (`assets/`, no build chain) over a JSON API and a live stream of server-sent events.
//!
//! Layout: [`Dashboard`] (the bound listener and who may log in), `login` (operator tokens, the session
//! cookie, the extractor every route but the login takes), `routes` (the JSON API: `/api/status`,
//! `/api/rounds`, `/api/rounds/{id}`, `/api/sites`, `/api/samples/{id}`, and the manager's dispatch and
//! cancel, applied through the same handlers and audit trail as `swabctl`'s), `live` (`/api/events`: the
//! cells' statuses, results and telemetry as they arrive; a client that falls behind is dropped).
//!
//! It binds to loopback unless told otherwise ([`Dashboard::bind`]): deployments put it behind a TLS
//! reverse proxy (docs/configuration.md, "Dashboard").

mod live;
mod login;
mod routes;

use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use tokio::sync::watch;

pub use login::{token_digest, OperatorToken};

use crate::core::Core;
use crate::CoordError;

/// Largest request body the dashboard reads (a dispatch or a cancel is a few hundred bytes).
const MAX_BODY_BYTES: usize = 16 << 10;

/// The dashboard's listener and the operators who may log in.
#[derive(Debug)]
pub struct Dashboard {
    listener: std::net::TcpListener,
    operators: Vec<OperatorToken>,
}

impl Dashboard {
    /// Binds `addr`. A non-loopback address is refused unless `allow_remote` (a deployment that puts the
    /// dashboard behind its TLS proxy on another host); at least one operator token is required, since
    /// every page and call needs a login.
    pub fn bind(
        addr: SocketAddr,
        allow_remote: bool,
        operators: Vec<OperatorToken>,
    ) -> Result<Self, CoordError> {
        if !addr.ip().is_loopback() && !allow_remote {
            return Err(CoordError::Dashboard(format!(
                "{addr} is not a loopback address: the dashboard serves plain HTTP and binds to loopback \
                 (127.0.0.1 / ::1) behind a TLS reverse proxy; set [http] allow_remote = true to bind it \
                 elsewhere"
            )));
        }
        if operators.is_empty() {
            return Err(CoordError::Dashboard(
                "no operator can log in: give at least one [http.operator_tokens] NAME = \"SHA-256 of the token\" \
                 (swab-coordinator operators token NAME prints a token and its digest)"
                    .into(),
            ));
        }
        let listener = std::net::TcpListener::bind(addr)
            .map_err(|e| CoordError::Dashboard(format!("cannot listen on {addr}: {e}")))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| CoordError::Dashboard(format!("listener on {addr}: {e}")))?;
        Ok(Dashboard { listener, operators })
    }

    /// Where it listens (the port chosen when bound to port 0).
    pub fn local_addr(&self) -> Result<SocketAddr, CoordError> {
        self.listener.local_addr().map_err(|e| CoordError::Dashboard(format!("listener address: {e}")))
    }
}

/// What every route reads.
pub(crate) struct Web {
    pub core: Arc<Core>,
    pub session: zenoh::Session,
    pub operators: Vec<OperatorToken>,
    /// Ends the live streams when the coordinator stops (the server's graceful stop waits for them).
    pub shutdown: watch::Receiver<bool>,
}

/// Serves the dashboard until `shutdown` turns true; the telemetry subscriber runs beside it.
pub(crate) async fn serve(
    core: Arc<Core>,
    session: zenoh::Session,
    dashboard: Dashboard,
    mut shutdown: watch::Receiver<bool>,
) -> Result<(), CoordError> {
    let addr = dashboard.local_addr()?;
    let listener = tokio::net::TcpListener::from_std(dashboard.listener)
        .map_err(|e| CoordError::Dashboard(format!("listener on {addr}: {e}")))?;
    let telemetry = live::relay_telemetry(core.clone(), &session).await?;
    let web = Arc::new(Web { core, session, operators: dashboard.operators, shutdown: shutdown.clone() });
    let app: Router = routes::router(web).layer(axum::extract::DefaultBodyLimit::max(MAX_BODY_BYTES));
    tracing::info!(%addr, "dashboard listening on http://{addr}");
    let stop = async move {
        let _ = shutdown.wait_for(|s| *s).await;
    };
    let served = axum::serve(listener, app).with_graceful_shutdown(stop).await;
    telemetry.abort();
    served.map_err(|e| CoordError::Dashboard(format!("serving on {addr}: {e}")))
}
