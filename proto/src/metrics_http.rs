//! The Prometheus endpoint: `GET /metrics` in the text exposition format
//! for one registry (both binaries serve it on `--metrics-listen`), and the
//! registry both binaries start from: it carries the process's own
//! `process_*` metrics (CPU seconds, resident memory, open file descriptors,
//! threads), as the prometheus crate collects them on Linux.

use std::future::Future;
use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus::{Encoder, Registry, TextEncoder};

/// A fresh registry holding this process's `process_*` metrics (Linux; on
/// other systems the registry starts empty).
pub fn registry_with_process_metrics() -> Registry {
    let r = Registry::new();
    #[cfg(target_os = "linux")]
    r.register(Box::new(
        prometheus::process_collector::ProcessCollector::for_self(),
    ))
    .expect("a fresh registry takes the process collector");
    r
}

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

#[cfg(all(test, target_os = "linux"))]
mod process_tests {
    use super::*;

    #[test]
    fn the_registry_reports_the_process() {
        let names: Vec<String> = registry_with_process_metrics()
            .gather()
            .iter()
            .map(|f| f.name().to_owned())
            .collect();
        for want in [
            "process_cpu_seconds_total",
            "process_resident_memory_bytes",
            "process_open_fds",
            "process_threads",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} missing: {names:?}");
        }
    }
}
