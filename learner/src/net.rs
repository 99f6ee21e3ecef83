//! What both gRPC servers (`serve`, `serve-policy`) share: their listeners,
//! the runtime they run on, a server builder with TLS, the health service,
//! the `/metrics` task, the stop signal as a future, and ending a task
//! within a grace.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use dialnav_proto::metrics_http::Watchdog;
use prometheus::Registry;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic::transport::{Server, ServerTlsConfig};

use crate::run::error::LearnerError;

/// The listeners a server runs on (tests bind port 0).
#[derive(Debug)]
pub struct Listeners {
    /// gRPC.
    pub grpc: tokio::net::TcpListener,
    /// Prometheus `/metrics`, if any.
    pub metrics: Option<tokio::net::TcpListener>,
}

/// A multi-threaded runtime of `workers` threads with timers and I/O.
pub fn runtime(workers: usize) -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(workers)
        .enable_all()
        .build()
}

/// A tonic server builder, serving TLS where `tls` is given.
pub fn server_builder(tls: Option<&ServerTlsConfig>) -> Result<Server, LearnerError> {
    let builder = Server::builder();
    match tls {
        None => Ok(builder),
        Some(tls) => builder.tls_config(tls.clone()).map_err(|e| {
            LearnerError::Tls(dialnav_proto::tls::TlsError::Config {
                flags: "--tls-cert/--tls-key/--tls-client-ca",
                message: dialnav_proto::tls::error_chain(&e),
            })
        }),
    }
}

/// A health service that reports `S` SERVING, and its reporter.
pub async fn health_serving<S: tonic::server::NamedService>() -> (
    tonic_health::server::HealthReporter,
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
) {
    let (reporter, service) = tonic_health::server::health_reporter();
    reporter.set_serving::<S>().await;
    (reporter, service)
}

/// Completes once `stop` holds `true`.
pub async fn until_true(mut stop: watch::Receiver<bool>) {
    let _ = stop.wait_for(|v| *v).await;
}

/// Serves `registry` on `/metrics` (and `/healthz`, by `watchdog` where
/// given) on `listener` until `stop` holds `true`.
pub fn spawn_metrics(
    listener: Option<tokio::net::TcpListener>,
    registry: Registry,
    watchdog: Option<Arc<Watchdog>>,
    stop: watch::Receiver<bool>,
) -> Option<JoinHandle<std::io::Result<()>>> {
    listener.map(|listener| {
        tokio::spawn(dialnav_proto::metrics_http::serve_metrics(
            listener,
            registry,
            None,
            watchdog,
            until_true(stop),
        ))
    })
}

/// Awaits `task` for at most `grace`, then aborts it (and awaits that);
/// `None` where it had to be aborted.
pub async fn end_within<T>(
    mut task: JoinHandle<T>,
    grace: Duration,
) -> Option<Result<T, tokio::task::JoinError>> {
    match tokio::time::timeout(grace, &mut task).await {
        Ok(joined) => Some(joined),
        Err(_) => {
            task.abort();
            let _ = task.await;
            None
        }
    }
}

/// The process's stop signal (SIGTERM or Ctrl-C), as a future.
pub fn stop_signal() -> impl Future<Output = ()> + Send + 'static {
    dialnav_proto::shutdown::shutdown_signal()
}
