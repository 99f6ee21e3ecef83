//! `learner serve`: the engine of local mode behind gRPC (`dialnav.v1`).
//! Actors join, follow the weights stream and push trajectory chunks; the
//! engine trains on batches of `ppo.num_envs` environments gathered from
//! them. A bounded queue between the service and the engine makes a slow
//! learner slow its actors down (the push call waits), so memory stays
//! bounded.
//!
//! Sync mode: the intake accepts chunks of the current policy version until
//! the batch has `num_envs` environments and tells actors whether it wants
//! more (`PushReply.want_more`); anything else of that version is dropped as
//! stale. Async mode: chunks up to `max_policy_lag` versions old are
//! accepted and the PPO ratio is taken against their behaviour
//! log-probabilities.
//!
//! - [`service`]: the tonic handlers;
//! - [`intake`]: accept / stale / refuse, as a pure decision;
//! - [`transport`]: the engine's side (publish, gather batches);
//! - [`ingest`]: the ingest-only benchmark's engine;
//! - [`slots`]: sync mode's env slots (the table; not yet wired into the
//!   service);
//! - this module: the shared hub and the lifecycle — tasks and shutdown.
//!
//! Tasks: the gRPC server and the metrics server run on the runtime, the
//! engine on its own thread (it owns the model); [`serve`] awaits all three.

mod ingest;
mod intake;
mod service;
pub mod slots;
mod transport;

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dialnav_common::agent::rollout::{StalenessPolicy, TrajectoryChunk};
use dialnav_common::env::input::RunShape;
use dialnav_proto::MAX_MESSAGE_BYTES;
use dialnav_proto::auth::{BearerToken, require_bearer};
use dialnav_proto::pb::{self, learner_server::LearnerServer};
use dialnav_proto::trajectory::{ChunkSpec, decoded_chunk_bytes};
use dialnav_proto::weights::run_complete_marker;
use tokio::sync::{mpsc, watch};
use tonic::service::interceptor::InterceptedService;

use crate::LearnerError;
use crate::config::RunConfig;
use crate::engine::{EngineHooks, EngineObserver, RunOptions, run_engine};
use crate::metrics::LearnerMetrics;
use crate::run_dir::Summary;
use intake::Intake;
use service::Service;
use transport::GrpcTransport;

/// Most environments one actor may run (one chunk's `num_envs`).
pub const MAX_ACTOR_ENVS: usize = 4096;

/// The most environments one actor of this run may run: [`MAX_ACTOR_ENVS`],
/// or fewer where a chunk that wide would decode past the message limit
/// (the join refuses more, so no chunk of a joined actor is ever refused for
/// its size).
fn max_actor_envs(config: &RunConfig, shape: RunShape) -> usize {
    let fits = |b: usize| {
        decoded_chunk_bytes(
            b,
            config.ppo.n_steps,
            shape.input_dim,
            config.policy.lstm_hidden as usize,
        ) <= MAX_MESSAGE_BYTES
    };
    (1..=MAX_ACTOR_ENVS).rev().find(|&b| fits(b)).unwrap_or(1)
}

/// How long a stop request waits for the engine to checkpoint and return.
const ENGINE_STOP_GRACE: Duration = Duration::from_secs(60);

/// Calls one connection may have open at once (an actor needs two: its
/// weights stream and one push).
const CALLS_PER_CONNECTION: usize = 8;

/// What `learner serve` needs besides the run.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Require this bearer token on every call.
    pub token: Option<BearerToken>,
    /// Which chunks an update may use.
    pub staleness: StalenessPolicy,
    /// Actors to wait for before the first update.
    pub min_actors: usize,
    /// Chunks the queue between service and engine holds.
    pub queue_chunks: usize,
    /// Write `RUN_DIR/last` at least this often (seconds), besides evaluations.
    pub checkpoint_seconds: f64,
    /// How long open streams get to end after a stop.
    pub shutdown_grace: Duration,
    /// Largest message decoded; a bigger frame is `OUT_OF_RANGE`.
    pub max_message_bytes: usize,
    /// Benchmark: accept and count chunks, never update (the policy stays at
    /// version 0); measures the learner's ingest capacity.
    pub ingest_only: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            token: None,
            staleness: StalenessPolicy::Sync,
            min_actors: 1,
            queue_chunks: 8,
            checkpoint_seconds: 60.0,
            shutdown_grace: Duration::from_secs(5),
            max_message_bytes: MAX_MESSAGE_BYTES,
            ingest_only: false,
        }
    }
}

/// The listeners `serve` runs on (tests bind port 0).
#[derive(Debug)]
pub struct Listeners {
    /// gRPC.
    pub grpc: tokio::net::TcpListener,
    /// Prometheus `/metrics`, if any.
    pub metrics: Option<tokio::net::TcpListener>,
}

/// One policy version, encoded once for every stream.
#[derive(Debug)]
struct Published {
    pieces: Vec<pb::WeightsChunk>,
    /// The pieces say the run is complete (streams end after them).
    complete: bool,
}

/// State shared by the service handlers and the engine's transport.
struct Hub {
    config: RunConfig,
    domain_toml: String,
    shape: RunShape,
    spec: ChunkSpec,
    incarnation: u64,
    resumed: bool,
    options: ServeOptions,
    metrics: Arc<LearnerMetrics>,
    intake: Mutex<Intake>,
    weights: watch::Sender<Option<Arc<Published>>>,
    connected: watch::Sender<usize>,
    /// The engine should stop (checkpoint and return).
    engine_stop: watch::Sender<bool>,
    /// Streams and servers should end.
    server_stop: watch::Sender<bool>,
    queue: mpsc::Sender<TrajectoryChunk>,
}

impl Hub {
    /// The hub of a run of `shape`, and the receiving end of its queue.
    fn new(
        config: &RunConfig,
        opts: &RunOptions,
        options: &ServeOptions,
        shape: RunShape,
        metrics: Arc<LearnerMetrics>,
    ) -> (Arc<Hub>, mpsc::Receiver<TrajectoryChunk>) {
        let (queue, queue_rx) = mpsc::channel(options.queue_chunks.max(1));
        let hub = Hub {
            domain_toml: opts.domain_toml.clone(),
            shape,
            spec: ChunkSpec {
                obs_dim: shape.input_dim,
                num_actions: shape.num_actions,
                n_steps: config.ppo.n_steps,
                lstm_hidden: config.policy.lstm_hidden as usize,
                max_envs: max_actor_envs(config, shape),
                max_steps: config.env.max_steps,
            },
            incarnation: rand::random(),
            resumed: opts.resume,
            metrics,
            intake: Mutex::new(Intake::new(options.staleness, config.ppo.num_envs)),
            weights: watch::channel(None).0,
            connected: watch::channel(0).0,
            engine_stop: watch::channel(false).0,
            server_stop: watch::channel(false).0,
            queue,
            options: options.clone(),
            config: config.clone(),
        };
        (Arc::new(hub), queue_rx)
    }

    fn intake(&self) -> std::sync::MutexGuard<'_, Intake> {
        self.intake.lock().unwrap_or_else(|e| e.into_inner())
    }
}

async fn until_true(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// Trains `config` behind gRPC on `listeners` until `total_steps` or until
/// `shutdown` completes (then: final checkpoint, streams ended, return within
/// `shutdown_grace`). Writes the same run directory as local mode.
pub async fn serve(
    listeners: Listeners,
    config: RunConfig,
    opts: RunOptions,
    options: ServeOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<Summary, LearnerError> {
    let sim = opts.sim(&config)?;
    let shape = RunShape::new(config.train.method.input_kind(), &sim);
    let metrics = Arc::new(LearnerMetrics::new());
    if opts.resume {
        // The counters continue from the checkpoint from the first scrape on.
        let state = crate::checkpoint::read_state(&opts.run_dir.join("last"))?;
        metrics.started(
            state.env_steps,
            dialnav_common::agent::rollout::PolicyVersion(state.updates),
        );
    }
    let (hub, queue_rx) = Hub::new(&config, &opts, &options, shape, metrics.clone());

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<Service>>().await;
    let learner_service = InterceptedService::new(
        LearnerServer::new(Service { hub: hub.clone() })
            .max_decoding_message_size(options.max_message_bytes)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
        require_bearer(options.token.clone()),
    );
    let grpc = tokio::spawn(
        // Memory stays bounded: at most CALLS_PER_CONNECTION calls per
        // connection, each holding at most one decoded frame
        // (max_message_bytes) besides the queue's queue_chunks chunks.
        tonic::transport::Server::builder()
            .concurrency_limit_per_connection(CALLS_PER_CONNECTION)
            .http2_keepalive_interval(Some(Duration::from_secs(10)))
            .http2_keepalive_timeout(Some(Duration::from_secs(10)))
            .add_service(health_service)
            .add_service(learner_service)
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listeners.grpc),
                until_true(hub.server_stop.subscribe()),
            ),
    );
    let metrics_task = listeners.metrics.map(|listener| {
        let m = metrics.clone();
        tokio::spawn(dialnav_proto::metrics_http::serve_metrics(
            listener,
            metrics.registry.clone(),
            Some(Arc::new(move || m.before_scrape())),
            until_true(hub.server_stop.subscribe()),
        ))
    });

    let (done_tx, mut done_rx) = tokio::sync::oneshot::channel();
    let engine = {
        let hub = hub.clone();
        let runtime = tokio::runtime::Handle::current();
        std::thread::spawn(move || {
            let transport = GrpcTransport {
                hub: hub.clone(),
                queue: queue_rx,
                runtime,
                waited_for_actors: false,
            };
            let result = if hub.options.ingest_only {
                ingest::run(transport, &opts)
            } else {
                let hooks = EngineHooks {
                    observer: &*hub.metrics,
                    checkpoint_seconds: Some(hub.options.checkpoint_seconds),
                };
                run_engine(
                    &hub.config,
                    &opts,
                    sim,
                    "serve",
                    |_| transport,
                    &hooks,
                    &mut std::io::stdout(),
                )
            };
            let _ = done_tx.send(());
            result
        })
    };
    tokio::pin!(shutdown);
    tokio::select! {
        _ = &mut shutdown => {
            tracing::info!("stop requested: ending the run cooperatively");
            hub.engine_stop.send_replace(true);
            // The engine stops at its next batch boundary (after at most one
            // update or evaluation); never wait without bound.
            if tokio::time::timeout(ENGINE_STOP_GRACE, &mut done_rx).await.is_err() {
                hub.server_stop.send_replace(true);
                return Err(LearnerError::EngineStuck {
                    seconds: ENGINE_STOP_GRACE.as_secs(),
                });
            }
        }
        _ = &mut done_rx => {}
    }
    let result = engine.join().unwrap_or(Err(LearnerError::EnginePanicked));
    if let Ok(summary) = &result
        && summary.env_steps >= config.train.total_steps
    {
        // Tell actors the run is over; give their streams a moment to drain.
        hub.weights.send_replace(Some(Arc::new(Published {
            pieces: run_complete_marker(hub.incarnation),
            complete: true,
        })));
        let mut connected = hub.connected.subscribe();
        let _ = tokio::time::timeout(
            options.shutdown_grace.min(Duration::from_secs(2)),
            connected.wait_for(|n| *n == 0),
        )
        .await;
    }
    health.set_not_serving::<LearnerServer<Service>>().await;
    hub.server_stop.send_replace(true);
    let mut grpc = grpc;
    match tokio::time::timeout(options.shutdown_grace, &mut grpc).await {
        Ok(Ok(Err(e))) => tracing::warn!(error = %e, "gRPC server"),
        Ok(_) => {}
        Err(_) => {
            tracing::warn!("open streams outlived the shutdown grace; closing them");
            grpc.abort();
            let _ = grpc.await;
        }
    }
    if let Some(mut task) = metrics_task
        && tokio::time::timeout(options.shutdown_grace, &mut task)
            .await
            .is_err()
    {
        task.abort();
        let _ = task.await;
    }
    result
}
