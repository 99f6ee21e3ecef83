//! The Prometheus endpoint: `GET /metrics` in the text exposition format
//! for one registry (both binaries serve it on `--metrics-listen`), and the
//! registry both binaries start from: it carries the process's own
//! `process_*` metrics (CPU seconds, resident memory, open file descriptors,
//! threads), as the prometheus crate collects them on Linux, and
//! `dialnav_build_info`. Beside it, `GET /healthz` for liveness probes: 200
//! unless a [`Watchdog`] has seen one piece of work run past its limit (a
//! hung update or rollout), then 503 naming how long.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus::{Encoder, Registry, TextEncoder};

/// A fresh registry holding this process's `process_*` metrics (Linux) and
/// `dialnav_build_info{version, revision}` (always 1).
pub fn registry_with_process_metrics() -> Registry {
    let r = Registry::new();
    #[cfg(target_os = "linux")]
    r.register(Box::new(
        prometheus::process_collector::ProcessCollector::for_self(),
    ))
    .expect("a fresh registry takes the process collector");
    let info = prometheus::IntGaugeVec::new(
        prometheus::Opts::new(
            "dialnav_build_info",
            "What this binary was built from (always 1).",
        ),
        &["version", "revision"],
    )
    .expect("valid metric");
    info.with_label_values(&[crate::build_info::VERSION, crate::build_info::REVISION])
        .set(1);
    r.register(Box::new(info))
        .expect("a fresh registry takes build_info");
    r
}

/// Watches the one piece of work a process does at a time (the learner's
/// update, an actor's rollout): [`Watchdog::busy`] when it starts,
/// [`Watchdog::idle`] when it ends. Waiting (for chunks, for weights, for a
/// learner) is idle, so only work that overruns `limit` counts as stalled.
#[derive(Debug)]
pub struct Watchdog {
    limit: Duration,
    busy_since: Mutex<Option<Instant>>,
}

impl Watchdog {
    /// A watchdog that calls work running past `limit` stalled.
    pub fn new(limit: Duration) -> Watchdog {
        Watchdog {
            limit,
            busy_since: Mutex::new(None),
        }
    }

    fn since(&self) -> std::sync::MutexGuard<'_, Option<Instant>> {
        self.busy_since.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Work starts (a no-op if it already runs).
    pub fn busy(&self) {
        self.since().get_or_insert_with(Instant::now);
    }

    /// Work ended; the process waits.
    pub fn idle(&self) {
        *self.since() = None;
    }

    /// How long the current work has run, when that is past the limit.
    pub fn stalled(&self) -> Option<Duration> {
        self.since()
            .map(|t| t.elapsed())
            .filter(|busy| *busy > self.limit)
    }

    /// The limit.
    pub fn limit(&self) -> Duration {
        self.limit
    }
}

/// Runs just before each scrape (to refresh gauges such as "seconds since").
pub type BeforeScrape = Arc<dyn Fn() + Send + Sync>;

#[derive(Clone)]
struct Scrape {
    registry: Registry,
    before: Option<BeforeScrape>,
    watchdog: Option<Arc<Watchdog>>,
}

async fn healthz(State(s): State<Scrape>) -> impl IntoResponse {
    match s
        .watchdog
        .as_ref()
        .and_then(|w| w.stalled().map(|d| (d, w.limit())))
    {
        None => (StatusCode::OK, "ok\n".to_owned()),
        Some((busy, limit)) => (
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "stalled: one piece of work has run for {:.0} s (limit {:.0} s)\n",
                busy.as_secs_f64(),
                limit.as_secs_f64()
            ),
        ),
    }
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

/// Serves `/metrics` and `/healthz` (by `watchdog`; always 200 without
/// one) on `listener` until `shutdown` completes.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    registry: Registry,
    before: Option<BeforeScrape>,
    watchdog: Option<Arc<Watchdog>>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = Router::new()
        .route("/metrics", get(metrics))
        .route("/healthz", get(healthz))
        .with_state(Scrape {
            registry,
            before,
            watchdog,
        });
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
            "dialnav_build_info",
            "process_cpu_seconds_total",
            "process_resident_memory_bytes",
            "process_open_fds",
            "process_threads",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} missing: {names:?}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_work_past_the_limit_is_stalled() {
        let w = Watchdog::new(Duration::from_millis(50));
        assert_eq!(w.stalled(), None, "idle from the start");
        w.busy();
        assert_eq!(w.stalled(), None, "busy within the limit");
        std::thread::sleep(Duration::from_millis(80));
        w.busy(); // still the same piece of work
        assert!(w.stalled().is_some_and(|d| d >= Duration::from_millis(80)));
        w.idle();
        assert_eq!(w.stalled(), None, "waiting is never a stall");
        std::thread::sleep(Duration::from_millis(80));
        assert_eq!(w.stalled(), None);
    }

    /// `/healthz` answers 200 until the watchdog's work overruns, then 503
    /// naming how long; `/metrics` carries `dialnav_build_info`.
    #[tokio::test]
    async fn healthz_follows_the_watchdog() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let w = Arc::new(Watchdog::new(Duration::from_millis(20)));
        let (stop, rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_metrics(
            listener,
            registry_with_process_metrics(),
            None,
            Some(w.clone()),
            async move {
                let _ = rx.await;
            },
        ));
        let get = |path: &'static str| async move {
            use tokio::io::{AsyncReadExt, AsyncWriteExt};
            let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
            let req = format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
            s.write_all(req.as_bytes()).await.unwrap();
            let mut out = String::new();
            s.read_to_string(&mut out).await.unwrap();
            out
        };
        assert!(get("/healthz").await.starts_with("HTTP/1.1 200"));
        w.busy();
        tokio::time::sleep(Duration::from_millis(40)).await;
        let stalled = get("/healthz").await;
        assert!(stalled.starts_with("HTTP/1.1 503"), "{stalled}");
        assert!(
            stalled.contains("stalled") && stalled.contains("limit 0 s"),
            "{stalled}"
        );
        w.idle();
        assert!(get("/healthz").await.starts_with("HTTP/1.1 200"));
        let metrics = get("/metrics").await;
        let line = format!(
            "dialnav_build_info{{revision=\"{}\",version=\"{}\"}} 1",
            crate::build_info::REVISION,
            crate::build_info::VERSION
        );
        assert!(metrics.contains(&line), "{metrics}");
        stop.send(()).unwrap();
        server.await.unwrap().unwrap();
    }
}
