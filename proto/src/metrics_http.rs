//! The Prometheus endpoint: `GET /metrics` in the text exposition format
//! for one registry (both binaries serve it on `--metrics-listen`).

use std::future::Future;
use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus::{Encoder, Registry, TextEncoder};

/// Runs just before each scrape (to refresh gauges such as "seconds since").
pub type BeforeScrape = Arc<dyn Fn() + Send + Sync>;

#[derive(Clone)]
struct Scrape {
    registry: Registry,
    before: Option<BeforeScrape>,
}

async fn metrics(State(s): State<Scrape>) -> impl IntoResponse {
    if let Some(f) = &s.before {
        f();
    }
    let mut body = Vec::new();
    match TextEncoder::new().encode(&s.registry.gather(), &mut body) {
        Ok(()) => (
            StatusCode::OK,
            [(header::CONTENT_TYPE, prometheus::TEXT_FORMAT)],
            body,
        ),
        Err(e) => (
            StatusCode::INTERNAL_SERVER_ERROR,
            [(header::CONTENT_TYPE, "text/plain")],
            e.to_string().into_bytes(),
        ),
    }
}

/// Serves `/metrics` on `listener` until `shutdown` completes.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    registry: Registry,
    before: Option<BeforeScrape>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = Router::new()
        .route("/metrics", get(metrics))
        .with_state(Scrape { registry, before });
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
}
