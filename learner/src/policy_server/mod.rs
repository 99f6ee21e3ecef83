//! `learner serve-policy`: a trained checkpoint behind gRPC
//! (`dialnav.v1.Policy`, `proto/dialnav/v1/policy.proto`) for a robot. One
//! session per conversation keeps the policy's recurrent state and the
//! tracker; a robot sends what it perceived each turn and gets the action.
//!
//! - [`sessions`]: the session table — the cap, the TTL, and the turns of
//!   many sessions decided in one forward pass (pure apart from the model);
//! - [`service`]: the tonic handlers;
//! - [`client`]: the server as an evaluation `Agent` (`eval --policy-server`);
//! - this module: the options, the metrics, the batching thread that owns
//!   the table, and [`serve_policy`], which runs and awaits every task.
//!
//! Batching: handlers send their calls to one thread that owns the model
//! and the sessions; it takes every call waiting (up to `max_batch` turns)
//! and answers all their turns with one forward pass. A lone call is
//! answered at once: nothing waits for a batch to fill.

pub mod client;
pub mod service;
pub mod sessions;

use std::future::Future;
use std::time::{Duration, Instant};

use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::env::sim::Sim;
use dialnav_proto::auth::{BearerToken, require_bearer};
use dialnav_proto::pb::policy_server::PolicyServer;
use dialnav_proto::policy::{OpenSession, Perceived};
use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Registry};
use tokio::sync::{mpsc, oneshot, watch};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;

use crate::LearnerError;
use crate::config::Method;
use crate::serve::Listeners;
use sessions::{SessionError, SessionId, SessionTable, Turned};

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

/// The policy server's Prometheus metrics.
#[derive(Debug, Clone)]
pub struct PolicyMetrics {
    /// The registry `/metrics` serves.
    pub registry: Registry,
    /// Sessions open.
    pub open_sessions: IntGauge,
    /// Sessions opened.
    pub sessions_opened: IntCounter,
    /// Sessions refused at the cap.
    pub sessions_refused: IntCounter,
    /// Sessions dropped after their TTL.
    pub sessions_expired: IntCounter,
    /// Turns answered.
    pub acts: IntCounter,
    /// Seconds from an `Act` call's arrival to its answer.
    pub act_duration: Histogram,
    /// Turns per forward pass.
    pub batch_size: Histogram,
}

impl PolicyMetrics {
    /// Every metric, registered in a fresh registry.
    pub fn new() -> PolicyMetrics {
        let r = dialnav_proto::metrics_http::registry_with_process_metrics();
        let int_gauge = |name: &str, help: &str| {
            let g = IntGauge::new(name, help).expect("valid metric");
            r.register(Box::new(g.clone())).expect("unique metric");
            g
        };
        let counter = |name: &str, help: &str| {
            let c = IntCounter::new(name, help).expect("valid metric");
            r.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let histogram = |name: &str, help: &str, buckets: Vec<f64>| {
            let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets))
                .expect("valid metric");
            r.register(Box::new(h.clone())).expect("unique metric");
            h
        };
        PolicyMetrics {
            open_sessions: int_gauge("dialnav_policy_open_sessions", "Sessions open."),
            sessions_opened: counter("dialnav_policy_sessions_opened_total", "Sessions opened."),
            sessions_refused: counter(
                "dialnav_policy_sessions_refused_total",
                "OpenSession calls refused at --max-sessions.",
            ),
            sessions_expired: counter(
                "dialnav_policy_sessions_expired_total",
                "Sessions dropped after --session-ttl idle.",
            ),
            acts: counter("dialnav_policy_acts_total", "Turns answered."),
            act_duration: histogram(
                "dialnav_policy_act_seconds",
                "Seconds from an Act call's arrival to its answer.",
                prometheus::exponential_buckets(0.0001, 2.0, 16).expect("buckets"),
            ),
            batch_size: histogram(
                "dialnav_policy_batch_size",
                "Turns decided per forward pass.",
                prometheus::exponential_buckets(1.0, 2.0, 8).expect("buckets"),
            ),
            registry: r,
        }
    }
}

impl Default for PolicyMetrics {
    fn default() -> Self {
        PolicyMetrics::new()
    }
}

/// Where a turn's outcome goes.
type ActReplyTo = oneshot::Sender<Result<Turned, SessionError>>;

/// A call for the batching thread.
#[derive(Debug)]
enum Call {
    Open(
        OpenSession,
        oneshot::Sender<Result<SessionId, SessionError>>,
    ),
    Act(
        String,
        Perceived,
        oneshot::Sender<Result<Turned, SessionError>>,
    ),
    Close(String, oneshot::Sender<Result<(), SessionError>>),
    /// Drop the sessions past their TTL.
    Expire,
}

/// The batching thread: owns the table, answers calls until every sender
/// is gone.
fn run_table(
    mut table: SessionTable,
    mut calls: mpsc::Receiver<Call>,
    max_batch: usize,
    metrics: PolicyMetrics,
) {
    while let Some(first) = calls.blocking_recv() {
        let now = Instant::now();
        let mut acts: Vec<(String, Perceived, ActReplyTo)> = Vec::new();
        let mut next = Some(first);
        while let Some(call) = next.take() {
            match call {
                Call::Open(open, reply) => {
                    let id = SessionId::random();
                    let r = table.open(id, open, now).map(|()| id);
                    match &r {
                        Ok(_) => metrics.sessions_opened.inc(),
                        Err(_) => metrics.sessions_refused.inc(),
                    }
                    let _ = reply.send(r);
                }
                Call::Act(id, p, reply) => acts.push((id, p, reply)),
                Call::Close(id, reply) => {
                    let _ = reply.send(table.close(&id));
                }
                Call::Expire => {
                    let n = table.expire(now);
                    metrics.sessions_expired.inc_by(n as u64);
                }
            }
            if acts.len() < max_batch {
                next = calls.try_recv().ok();
            }
        }
        if !acts.is_empty() {
            let requests: Vec<(&str, Perceived)> =
                acts.iter().map(|(id, p, _)| (id.as_str(), *p)).collect();
            let passes = table.forward_passes;
            let results = table.act(&requests, now);
            if table.forward_passes > passes {
                metrics
                    .batch_size
                    .observe(requests.len() as f64 / (table.forward_passes - passes) as f64);
            }
            for ((_, _, reply), r) in acts.into_iter().zip(results) {
                let _ = reply.send(r);
            }
        }
        metrics.open_sessions.set(table.len() as i64);
    }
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
        std::thread::spawn(move || run_table(table, calls_rx, max_batch, metrics))
    };
    let (stop, stop_rx) = watch::channel(false);
    let until_stop = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|v| *v).await;
    };
    let service = service::PolicyService {
        calls: calls.clone(),
        domain,
        method: policy.method,
        max_steps,
        ttl: options.session_ttl,
        metrics: metrics.clone(),
    };
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<PolicyServer<service::PolicyService>>()
        .await;
    let mut bearer = require_bearer(options.token.clone());
    let policy_service =
        InterceptedService::new(PolicyServer::new(service), move |req| bearer.call(req));
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &options.tls {
        builder =
            builder
                .tls_config(tls.clone())
                .map_err(|e| dialnav_proto::tls::TlsError::Config {
                    flags: "--tls-cert/--tls-key/--tls-client-ca",
                    message: dialnav_proto::tls::error_chain(&e),
                })?;
    }
    let grpc = tokio::spawn(
        builder
            .add_service(health_service)
            .add_service(policy_service)
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listeners.grpc),
                until_stop(stop_rx.clone()),
            ),
    );
    let metrics_task = listeners.metrics.map(|listener| {
        tokio::spawn(dialnav_proto::metrics_http::serve_metrics(
            listener,
            metrics.registry.clone(),
            None,
            None,
            until_stop(stop_rx.clone()),
        ))
    });
    // Expiry: a tick at a tenth of the TTL (at least every 10 s, at most
    // every 10 ms).
    let ticker = {
        let calls = calls.clone();
        let every =
            (options.session_ttl / 10).clamp(Duration::from_millis(10), Duration::from_secs(10));
        let stopped = until_stop(stop_rx.clone());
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
    let mut grpc = grpc;
    let served = match tokio::time::timeout(SHUTDOWN_GRACE, &mut grpc).await {
        Ok(served) => served,
        Err(_) => {
            tracing::warn!("calls outlived the shutdown grace; closing them");
            grpc.abort();
            grpc.await
        }
    };
    let _ = ticker.await;
    if let Some(m) = metrics_task {
        let _ = m.await;
    }
    // Every sender is gone with the server and the ticker: the thread ends.
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    if let Ok(Err(e)) = served {
        tracing::warn!(error = %e, "gRPC server");
    }
    Ok(())
}
