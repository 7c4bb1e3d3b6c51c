//! `GET /metrics` over plain HTTP/1 (`--metrics-listen`): the Prometheus
//! text page of [`Metrics`], its gauges read fresh at each scrape.

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use tokio::net::TcpListener;

use crate::domain::Stage;
use crate::metrics::CONTENT_TYPE;
use crate::state::ServerState;
use crate::store::now_ms;

/// Serves the page on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: TcpListener,
    state: ServerState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let router = Router::new()
        .route("/metrics", get(scrape))
        .with_state(state);
    axum::serve(listener, router)
        .with_graceful_shutdown(shutdown)
        .await
}

async fn scrape(State(state): State<ServerState>) -> Response {
    match refresh(&state).await {
        Ok(()) => (
            [(header::CONTENT_TYPE, CONTENT_TYPE)],
            state.metrics.encode(),
        )
            .into_response(),
        Err(error) => {
            tracing::warn!(%error, "metrics scrape could not read the database");
            (
                StatusCode::SERVICE_UNAVAILABLE,
                format!("the database could not be read: {error}\n"),
            )
                .into_response()
        }
    }
}

/// Sets the gauges from the database and the stream registry.
async fn refresh(state: &ServerState) -> crate::error::Result<()> {
    let metrics = &state.metrics;
    let counts = state.store.rounds_by_stage().await?;
    for stage in Stage::ALL {
        let rounds = counts
            .iter()
            .find(|(s, _)| *s == stage)
            .map_or(0, |(_, n)| *n);
        metrics.set_rounds(stage, rounds);
    }
    metrics.set_leases(state.store.live_leases(now_ms()).await?);
    metrics.set_robots_connected(state.sessions.robots_streaming());
    Ok(())
}
