//! `learner serve-policy`: a trained checkpoint behind gRPC
//! (`dialnav.v1.Policy`, `proto/dialnav/v1/policy.proto`) for a robot. One
//! session per conversation keeps the policy's recurrent state and the
//! tracker; a robot sends what it perceived each turn and gets the action.
//!
//! - [`sessions`]: the session table — the cap, the TTL, and the turns of
//!   many sessions decided in one forward pass (pure apart from the model);
//! - [`service`]: the tonic handlers;
//! - [`client`]: the server as an evaluation `Agent` (`eval --policy-server`);
//! - `batcher`: the batching thread that owns the model and the table;
//! - [`metrics`]: the server's Prometheus metrics;
//! - this module: the options and [`serve_policy`], which runs and awaits
//!   every task.
//!
//! Batching: handlers send their calls to one thread that owns the model
//! and the sessions; it takes every call waiting (up to `max_batch` turns)
//! and answers all their turns with one forward pass. A lone call is
//! answered at once: nothing waits for a batch to fill.

mod batcher;
pub mod client;
pub mod metrics;
pub mod service;
pub mod sessions;

use std::future::Future;
use std::time::Duration;

use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::env::sim::Sim;
use dialnav_proto::auth::{BearerToken, require_bearer};
use dialnav_proto::pb::policy_server::PolicyServer;
use tokio::sync::{mpsc, watch};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;

use crate::net::{self, Listeners};
use crate::policies::Method;
use crate::policy_server::batcher::Call;
use crate::policy_server::metrics::PolicyMetrics;
use crate::policy_server::sessions::SessionTable;
use crate::run::error::LearnerError;

/// What `serve-policy` needs besides the policy.
#[derive(Debug, Clone)]
pub struct PolicyServerOptions {
    /// Require this bearer token on every call.
    pub token: Option<BearerToken>,
    /// Serve over TLS.
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// Sessions open at most; `OpenSession` past it is RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// A session idle for longer expires.
    pub session_ttl: Duration,
    /// Turns decided in one forward pass at most.
    pub max_batch: usize,
}

impl Default for PolicyServerOptions {
    fn default() -> Self {
        PolicyServerOptions {
            token: None,
            tls: None,
            max_sessions: 1024,
            session_ttl: Duration::from_secs(600),
            max_batch: 64,
        }
    }
}

/// The policy a server serves.
#[derive(Debug)]
pub struct ServedPolicy {
    /// Its method.
    pub method: Method,
    /// The simulator of its run (domain, `max_steps`).
    pub sim: Sim,
    /// The model.
    pub model: ActorCritic,
}

/// How long calls in flight get to finish after the stop signal.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

/// Serves `policy` on `listeners` until `shutdown` completes; then ends the
/// servers (calls in flight are answered) and returns once every task has.
pub async fn serve_policy(
    listeners: Listeners,
    policy: ServedPolicy,
    options: PolicyServerOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), LearnerError> {
    let metrics = PolicyMetrics::new();
    let (calls, calls_rx) = mpsc::channel(options.max_batch.max(1) * 4);
    let domain = policy.sim.domain_arc();
    let max_steps = policy.sim.config().max_steps;
    let table = SessionTable::new(
        policy.model,
        policy.sim,
        policy.method.input_kind(),
        options.max_sessions,
        options.session_ttl,
    );
    let worker = {
        let metrics = metrics.clone();
        let max_batch = options.max_batch.max(1);
        std::thread::spawn(move || batcher::run_table(table, calls_rx, max_batch, metrics))
    };
    let (stop, stop_rx) = watch::channel(false);
    let service = service::PolicyService {
        calls: calls.clone(),
        domain,
        method: policy.method,
        max_steps,
        ttl: options.session_ttl,
        metrics: metrics.clone(),
    };
    // The reporter lives as long as the server (it owns the statuses' sender).
    let (_reporter, health_service) =
        net::health_serving::<PolicyServer<service::PolicyService>>().await;
    let mut bearer = require_bearer(options.token.clone());
    let policy_service =
        InterceptedService::new(PolicyServer::new(service), move |req| bearer.call(req));
    let mut builder = net::server_builder(options.tls.as_ref())?;
    let grpc = tokio::spawn(
        builder
            .add_service(health_service)
            .add_service(policy_service)
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listeners.grpc),
                net::until_true(stop_rx.clone()),
            ),
    );
    let metrics_task = net::spawn_metrics(
        listeners.metrics,
        metrics.registry.clone(),
        None,
        stop_rx.clone(),
    );
    // Expiry: a tick at a tenth of the TTL (at least every 10 s, at most
    // every 10 ms).
    let ticker = {
        let calls = calls.clone();
        let every =
            (options.session_ttl / 10).clamp(Duration::from_millis(10), Duration::from_secs(10));
        let stopped = net::until_true(stop_rx.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            tokio::pin!(stopped);
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        if calls.send(Call::Expire).await.is_err() {
                            return;
                        }
                    }
                    () = &mut stopped => return,
                }
            }
        })
    };
    drop(calls);
    shutdown.await;
    tracing::info!("stopping the policy server");
    let _ = stop.send(true);
    let served = net::end_within(grpc, SHUTDOWN_GRACE).await;
    if served.is_none() {
        tracing::warn!("calls outlived the shutdown grace; closed them");
    }
    let _ = ticker.await;
    if let Some(m) = metrics_task {
        let _ = m.await;
    }
    // Every sender is gone with the server and the ticker: the thread ends.
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    if let Some(Ok(Err(e))) = served {
        tracing::warn!(error = %e, "gRPC server");
    }
    Ok(())
}
