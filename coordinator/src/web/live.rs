//! `/api/events`: the live stream as server-sent events (`status`, `result`, `telemetry`; data: the
//! message's JSON, as on the wire). Telemetry reaches it from the cells' `telemetry` keys, believed like
//! every put of a cell: sealed by that cell's enrolled key, fresh, about that cell. A client that falls
//! more than [`crate::core::LIVE_BACKLOG`] events behind is dropped (its stream ends; the page reconnects)
//! rather than holding the coordinator back.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::State;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::stream::Stream;
use swab_common::proto::{self, Channel, TelemetrySample};
use tokio::sync::broadcast::error::RecvError;

use super::login::Operator;
use super::Web;
use crate::auth::same_cell;
use crate::core::Core;
use crate::events::from_cell;
use crate::CoordError;

/// Subscribes to every cell's telemetry and hands what is believed to the live stream.
pub(super) async fn relay_telemetry(
    core: Arc<Core>,
    session: &zenoh::Session,
) -> Result<tokio::task::JoinHandle<()>, CoordError> {
    let key = proto::all_cells_key(Channel::Telemetry);
    let sub = session
        .declare_subscriber(key.clone())
        .await
        .map_err(CoordError::zenoh(format!("subscribing to {key}")))?;
    Ok(tokio::spawn(async move {
        let mut refused = 0u64;
        while let Ok(sample) = sub.recv_async().await {
            // Nobody watching: not even the seal is checked.
            if core.live_feed.receiver_count() == 0 {
                continue;
            }
            let checked = from_cell::<TelemetrySample>(&core, &sample).and_then(|(plant, cell, t)| {
                same_cell("telemetry sample", (&plant, &cell), (&t.plant, &t.cell))?;
                Ok(t)
            });
            match checked {
                Ok(t) => core.publish_live("telemetry", &t),
                Err(e) => {
                    // At 50 Hz a misbehaving cell would flood the log: the first refusal and every 1000th.
                    if refused % 1000 == 0 {
                        tracing::warn!(
                            "telemetry on {} refused ({} so far): {e}",
                            sample.key_expr(),
                            refused + 1
                        );
                    }
                    refused += 1;
                }
            }
        }
    }))
}

pub(super) async fn events(
    State(web): State<Arc<Web>>,
    Operator(op): Operator,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let rx = web.core.live_feed.subscribe();
    let shutdown = web.shutdown.clone();
    tracing::info!(operator = %op, "dashboard live stream opened");
    let stream = futures_util::stream::unfold((rx, shutdown, op), |(mut rx, mut shutdown, op)| async move {
        let next = tokio::select! {
            n = rx.recv() => n,
            _ = shutdown.wait_for(|s| *s) => return None,
        };
        match next {
            Ok(ev) => {
                let event = Event::default().event(ev.kind).data(&*ev.data);
                Some((Ok(event), (rx, shutdown, op)))
            }
            Err(RecvError::Lagged(n)) => {
                tracing::warn!(operator = %op, "dashboard live stream dropped: the client fell {n} events behind");
                None
            }
            Err(RecvError::Closed) => None,
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}
