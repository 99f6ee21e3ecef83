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
//! Tasks: the gRPC server and the metrics server run on the runtime, the
//! engine on its own thread (it owns the model); [`serve`] awaits all three.

use std::collections::{HashSet, VecDeque};
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dialnav_common::env::domain::Domain;
use dialnav_common::env::input::InputKind;
use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{
    PolicyVersion, StalenessPolicy, TrajectoryChunk, WorkerSnapshot, policy_actions,
};
use dialnav_common::env::seeds::mix64;
use dialnav_common::env::sim::Sim;
use dialnav_proto::auth::{BearerToken, require_bearer};
use dialnav_proto::convert::{
    env_config_to_wire, method_to_wire, policy_config_to_wire, staleness_to_wire,
};
use dialnav_proto::pb::learner_server::{Learner as LearnerRpc, LearnerServer};
use dialnav_proto::pb::{self};
use dialnav_proto::trajectory::{ChunkIds, ChunkSpec, trajectory_from_wire};
use dialnav_proto::weights::encode_weights;
use dialnav_proto::{MAX_MESSAGE_BYTES, PROTO_VERSION, Rejection};
use futures_util::Stream;
use prost::Message;
use tokio::sync::{mpsc, watch};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};

use crate::LearnerError;
use crate::config::RunConfig;
use crate::local::EngineObserver;
use crate::local::{
    EngineHooks, EngineStart, LocalOptions, Summary, Transport, TransportError, input_dim,
    input_kind, run_engine,
};
use crate::metrics::LearnerMetrics;

/// Most environments one actor may run (one chunk's `num_envs`).
pub const MAX_ACTOR_ENVS: usize = 4096;

/// How long a stop request waits for the engine to checkpoint and return.
const ENGINE_STOP_GRACE: Duration = Duration::from_secs(60);

/// Calls one connection may have open at once (an actor needs two: its
/// weights stream and one push).
const CALLS_PER_CONNECTION: usize = 8;

/// Run ids the learner remembers (the most recent joins).
const KNOWN_RUNS: usize = 4096;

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
}

/// What the intake knows: the current version and how much of its batch
/// has arrived, and the run ids joins gave out.
#[derive(Debug, Default)]
struct Intake {
    current: PolicyVersion,
    batch_envs: usize,
    runs: HashSet<u64>,
    order: VecDeque<u64>,
    joins: u64,
}

impl Intake {
    fn register(&mut self, run_id: u64) {
        if self.runs.insert(run_id) {
            self.order.push_back(run_id);
        }
        while self.order.len() > KNOWN_RUNS {
            if let Some(old) = self.order.pop_front() {
                self.runs.remove(&old);
            }
        }
    }
}

/// State shared by the service handlers and the engine's transport.
struct Hub {
    config: RunConfig,
    domain_toml: String,
    kind: InputKind,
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
    fn intake(&self) -> std::sync::MutexGuard<'_, Intake> {
        self.intake.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn sync(&self) -> bool {
        self.options.staleness == StalenessPolicy::Sync
    }
}

async fn until_true(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// Counts an actor on the weights stream while it lives.
struct Connected(Arc<Hub>);

impl Connected {
    fn new(hub: Arc<Hub>) -> Connected {
        hub.connected.send_modify(|n| *n += 1);
        hub.metrics.connected_actors.inc();
        Connected(hub)
    }
}

impl Drop for Connected {
    fn drop(&mut self) {
        self.0.connected.send_modify(|n| *n = n.saturating_sub(1));
        self.0.metrics.connected_actors.dec();
    }
}

/// The engine's side: publishes versions, gathers batches.
struct GrpcTransport {
    hub: Arc<Hub>,
    queue: mpsc::Receiver<TrajectoryChunk>,
    runtime: tokio::runtime::Handle,
    waited_for_actors: bool,
}

impl Transport for GrpcTransport {
    fn publish(
        &mut self,
        version: PolicyVersion,
        weights: Arc<FlatWeights>,
    ) -> Result<(), TransportError> {
        let pieces = encode_weights(self.hub.incarnation, version, &weights);
        {
            let mut intake = self.hub.intake();
            intake.current = version;
            intake.batch_envs = 0;
        }
        self.hub
            .weights
            .send_replace(Some(Arc::new(Published { pieces })));
        Ok(())
    }

    fn next_chunk(&mut self) -> Result<Option<TrajectoryChunk>, TransportError> {
        let hub = self.hub.clone();
        let mut stop = hub.engine_stop.subscribe();
        let need = hub.config.ppo.num_envs;
        let first = !self.waited_for_actors;
        self.waited_for_actors = true;
        let queue = &mut self.queue;
        self.runtime.block_on(async move {
            if first && hub.options.min_actors > 0 {
                let mut connected = hub.connected.subscribe();
                let min = hub.options.min_actors;
                tokio::select! {
                    _ = connected.wait_for(|n| *n >= min) => {}
                    _ = stop.wait_for(|s| *s) => return Ok(None),
                }
            }
            let mut batch = Vec::new();
            let mut envs = 0;
            while envs < need {
                let chunk = tokio::select! {
                    c = queue.recv() => c,
                    _ = stop.wait_for(|s| *s) => return Ok(None),
                };
                let Some(chunk) = chunk else {
                    return Err(TransportError("the chunk queue closed".into()));
                };
                let current = hub.intake().current;
                if !hub.options.staleness.accepts(chunk.policy_version, current) {
                    hub.metrics.stale_chunks.inc();
                    continue;
                }
                // The lag the update sees: versions between the chunk's
                // behaviour policy and the one being trained.
                hub.metrics
                    .policy_lag
                    .observe((current.0 - chunk.policy_version.0) as f64);
                envs += chunk.num_envs;
                batch.push(chunk);
            }
            Ok(Some(TrajectoryChunk::concat_envs(batch)))
        })
    }

    fn snapshot(&mut self) -> Result<Option<WorkerSnapshot>, TransportError> {
        Ok(None)
    }
}

/// The gRPC service.
#[derive(Clone)]
struct Service {
    hub: Arc<Hub>,
}

fn precondition(field: &str, message: String) -> Status {
    Status::failed_precondition(format!("JoinRequest.{field}: {message}"))
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<pb::WeightsChunk, Status>> + Send>>;

struct WeightsState {
    rx: watch::Receiver<Option<Arc<Published>>>,
    stop: watch::Receiver<bool>,
    pending: VecDeque<pb::WeightsChunk>,
    complete: bool,
    _connected: Connected,
}

/// A frame the stream could not hand over: counted by reason, answered with
/// a message that names the message type.
fn refuse_frame(hub: &Hub, status: Status) -> Status {
    match status.code() {
        tonic::Code::OutOfRange => {
            hub.metrics.rejected(Rejection::Oversized);
            tracing::warn!(error = %status.message(), "oversized trajectory frame refused");
            Status::out_of_range(format!(
                "Trajectory: the frame exceeds the decoding limit of {} bytes ({})",
                hub.options.max_message_bytes,
                status.message()
            ))
        }
        tonic::Code::Internal => {
            hub.metrics.rejected(Rejection::Undecodable);
            tracing::warn!(error = %status.message(), "undecodable trajectory frame refused");
            Status::invalid_argument(format!(
                "Trajectory: the frame does not decode ({})",
                status.message()
            ))
        }
        // The actor went away or cancelled: nothing to count.
        _ => status,
    }
}

/// A push after the stop request (or once the queue has closed).
fn stopping() -> Status {
    Status::unavailable("PushTrajectories: the learner is stopping")
}

/// The chunk must come from a run this incarnation of the learner gave out.
fn check_run(hub: &Hub, ids: ChunkIds) -> Result<(), Status> {
    if ids.incarnation != hub.incarnation {
        return Err(Status::invalid_argument(format!(
            "Trajectory.incarnation: {}, the learner's is {} (it restarted); join again",
            ids.incarnation, hub.incarnation
        )));
    }
    if !hub.intake().runs.contains(&ids.run_id) {
        return Err(Status::invalid_argument(format!(
            "Trajectory.run_id: {} is not a run of this learner; join again",
            ids.run_id
        )));
    }
    Ok(())
}

/// What the intake does with a chunk.
enum Decision {
    /// Queued for the current batch.
    Accept {
        want_more: bool,
    },
    Stale,
    Future(PolicyVersion),
}

#[tonic::async_trait]
impl LearnerRpc for Service {
    async fn join(
        &self,
        request: Request<pb::JoinRequest>,
    ) -> Result<Response<pb::JoinResponse>, Status> {
        let r = request.into_inner();
        let hub = &self.hub;
        if r.proto_version != PROTO_VERSION {
            return Err(precondition(
                "proto_version",
                format!(
                    "the actor speaks dialnav.v1 revision {}, the learner {PROTO_VERSION}",
                    r.proto_version
                ),
            ));
        }
        let method = method_to_wire(hub.kind);
        if !r.methods.contains(&(method as i32)) {
            return Err(precondition(
                "methods",
                format!(
                    "the run trains {}; the actor offers {:?}",
                    method.as_str_name(),
                    r.methods
                        .iter()
                        .map(|m| pb::Method::try_from(*m)
                            .map(|m| m.as_str_name())
                            .unwrap_or("unknown"))
                        .collect::<Vec<_>>()
                ),
            ));
        }
        for (field, given, want) in [
            ("input_dim", r.input_dim as usize, hub.spec.obs_dim),
            ("num_actions", r.num_actions as usize, hub.spec.num_actions),
        ] {
            if given != 0 && given != want {
                return Err(precondition(
                    field,
                    format!("the actor expects {given}, the run has {want}"),
                ));
            }
        }
        let num_envs = match r.num_envs as usize {
            0 => hub.config.ppo.num_envs,
            n if n > MAX_ACTOR_ENVS => {
                return Err(Status::out_of_range(format!(
                    "JoinRequest.num_envs: {n}, at most {MAX_ACTOR_ENVS}"
                )));
            }
            n => n,
        };
        let (index, version) = {
            let mut intake = hub.intake();
            intake.register(r.run_id);
            intake.joins += 1;
            (intake.joins - 1, intake.current)
        };
        let seed = r.seed.unwrap_or_else(|| {
            if index == 0 && !hub.resumed {
                hub.config.train.seed
            } else {
                mix64(hub.config.train.seed ^ mix64(hub.incarnation ^ index))
            }
        });
        let actor: String = r.actor_id.chars().take(64).collect();
        tracing::info!(%actor, run_id = r.run_id, num_envs, seed, "actor joined");
        let (mode, max_policy_lag) = staleness_to_wire(hub.options.staleness);
        Ok(Response::new(pb::JoinResponse {
            incarnation: hub.incarnation,
            method: method as i32,
            env: Some(env_config_to_wire(&hub.config.env)),
            domain_toml: hub.domain_toml.clone(),
            policy: Some(policy_config_to_wire(&hub.config.policy)),
            num_envs: num_envs as u32,
            n_steps: hub.config.ppo.n_steps as u32,
            seed,
            policy_version: version.0,
            input_dim: hub.spec.obs_dim as u32,
            num_actions: hub.spec.num_actions as u32,
            mode: mode as i32,
            max_policy_lag,
            torch_threads: 1,
        }))
    }

    type WeightsStream = WeightsStream;

    async fn weights(
        &self,
        request: Request<pb::WeightsRequest>,
    ) -> Result<Response<WeightsStream>, Status> {
        let run_id = request.into_inner().run_id;
        if !self.hub.intake().runs.contains(&run_id) {
            return Err(Status::invalid_argument(format!(
                "WeightsRequest.run_id: {run_id} is not a run of this learner; join first"
            )));
        }
        let mut rx = self.hub.weights.subscribe();
        rx.mark_changed();
        let state = WeightsState {
            rx,
            stop: self.hub.server_stop.subscribe(),
            pending: VecDeque::new(),
            complete: false,
            _connected: Connected::new(self.hub.clone()),
        };
        let stream = futures_util::stream::unfold(state, |mut s| async move {
            loop {
                if let Some(piece) = s.pending.pop_front() {
                    return Some((Ok(piece), s));
                }
                if s.complete || *s.stop.borrow() {
                    return None;
                }
                tokio::select! {
                    changed = s.rx.changed() => if changed.is_err() { return None },
                    _ = s.stop.wait_for(|v| *v) => return None,
                }
                let published = s.rx.borrow_and_update().clone();
                if let Some(p) = published {
                    s.complete = p.pieces.iter().any(|c| c.run_complete);
                    s.pending.extend(p.pieces.iter().cloned());
                }
            }
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn push_trajectories(
        &self,
        request: Request<Streaming<pb::Trajectory>>,
    ) -> Result<Response<pb::PushReply>, Status> {
        let hub = &self.hub;
        let mut stream = request.into_inner();
        let mut reply = pb::PushReply {
            want_more: true,
            ..Default::default()
        };
        loop {
            let msg = match stream.message().await {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(status) => return Err(refuse_frame(hub, status)),
            };
            if *hub.engine_stop.borrow() {
                return Err(stopping());
            }
            hub.metrics.received_bytes.inc_by(msg.encoded_len() as u64);
            let collect_seconds = msg.collect_seconds;
            let (ids, chunk) = match trajectory_from_wire(msg, &hub.spec) {
                Ok(x) => x,
                Err(e) => {
                    hub.metrics.rejected(e.reason);
                    tracing::warn!(error = %e, "trajectory chunk refused");
                    return Err(e.into());
                }
            };
            if let Err(status) = check_run(hub, ids) {
                hub.metrics.rejected(Rejection::UnknownRun);
                return Err(status);
            }
            // A queue slot first (a slow learner slows actors here), then the
            // decision and the send under one lock: a chunk counted into the
            // batch is in the queue before the engine can publish a new
            // version.
            let mut stop = hub.engine_stop.subscribe();
            let permit = tokio::select! {
                p = hub.queue.reserve() => p.map_err(|_| stopping())?,
                _ = stop.wait_for(|s| *s) => return Err(stopping()),
            };
            let policy_version = chunk.policy_version;
            let decision = {
                let mut intake = hub.intake();
                let current = intake.current;
                if policy_version > current {
                    Decision::Future(current)
                } else if !hub.options.staleness.accepts(policy_version, current)
                    || (hub.sync() && intake.batch_envs >= hub.config.ppo.num_envs)
                {
                    Decision::Stale
                } else {
                    intake.batch_envs += chunk.num_envs;
                    permit.send(chunk);
                    Decision::Accept {
                        want_more: !hub.sync() || intake.batch_envs < hub.config.ppo.num_envs,
                    }
                }
            };
            match decision {
                Decision::Future(current) => {
                    hub.metrics.rejected(Rejection::FutureVersion);
                    return Err(Status::invalid_argument(format!(
                        "Trajectory.policy_version: {}, the learner's is {}",
                        policy_version.0, current.0
                    )));
                }
                Decision::Stale => {
                    hub.metrics.stale_chunks.inc();
                    reply.dropped_stale += 1;
                    reply.want_more = false;
                }
                Decision::Accept { want_more } => {
                    if collect_seconds.is_finite() && collect_seconds >= 0.0 {
                        hub.metrics.rollout_duration.observe(collect_seconds);
                    }
                    hub.metrics.accepted_chunks.inc();
                    reply.accepted += 1;
                    reply.want_more = want_more;
                }
            }
        }
        reply.policy_version = hub.intake().current.0;
        Ok(Response::new(reply))
    }
}

/// The ingest benchmark: publishes version 0 once, then takes batches and
/// counts them until `total_steps`, without training.
fn ingest(mut t: GrpcTransport, opts: &LocalOptions) -> Result<Summary, LearnerError> {
    let hub = t.hub.clone();
    let c = &hub.config;
    let model = dialnav_common::agent::policy::ActorCritic::new_seeded(
        &c.policy,
        hub.spec.obs_dim,
        hub.spec.num_actions,
        tch::Device::Cpu,
        c.train.seed,
    );
    t.publish(PolicyVersion(0), Arc::new(model.to_flat()))
        .map_err(LearnerError::Worker)?;
    let start = std::time::Instant::now();
    let mut env_steps = 0;
    while env_steps < c.train.total_steps {
        let Some(batch) = t.next_chunk().map_err(LearnerError::Worker)? else {
            break;
        };
        hub.intake().batch_envs = 0;
        env_steps += batch.env_steps;
        hub.metrics.env_steps.inc_by(batch.env_steps);
    }
    let wall_seconds = start.elapsed().as_secs_f64();
    let summary = Summary {
        method: c.train.method.name().to_owned(),
        env_steps,
        updates: 0,
        wall_seconds,
        env_steps_per_second: env_steps as f64 / wall_seconds.max(1e-9),
        best: None,
        run_dir: opts.run_dir.display().to_string(),
    };
    println!(
        "{}",
        serde_json::to_string(&summary).expect("summaries serialize")
    );
    Ok(summary)
}

/// Trains `config` behind gRPC on `listeners` until `total_steps` or until
/// `shutdown` completes (then: final checkpoint, streams ended, return within
/// `shutdown_grace`). Writes the same run directory as local mode.
pub async fn serve(
    listeners: Listeners,
    config: RunConfig,
    opts: LocalOptions,
    options: ServeOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<Summary, LearnerError> {
    let domain = Domain::from_toml_str(&opts.domain_toml, "domain")?;
    let sim = Sim::new(Arc::new(domain), config.env.clone(), "run config [env]")?;
    let kind = input_kind(config.train.method);
    let spec = ChunkSpec {
        obs_dim: input_dim(kind, &sim),
        num_actions: policy_actions(kind, &sim),
        n_steps: config.ppo.n_steps,
        lstm_hidden: config.policy.lstm_hidden as usize,
        max_envs: MAX_ACTOR_ENVS,
        max_steps: config.env.max_steps,
    };
    let metrics = Arc::new(LearnerMetrics::new());
    if opts.resume {
        // The counters continue from the checkpoint from the first scrape on.
        let state = crate::checkpoint::read_state(&opts.run_dir.join("last"))?;
        metrics.started(state.env_steps, PolicyVersion(state.updates));
    }
    let (queue, queue_rx) = mpsc::channel(options.queue_chunks.max(1));
    let hub = Arc::new(Hub {
        domain_toml: opts.domain_toml.clone(),
        kind,
        spec,
        incarnation: rand::random(),
        resumed: opts.resume,
        metrics: metrics.clone(),
        intake: Mutex::new(Intake::default()),
        weights: watch::channel(None).0,
        connected: watch::channel(0).0,
        engine_stop: watch::channel(false).0,
        server_stop: watch::channel(false).0,
        queue,
        options: options.clone(),
        config: config.clone(),
    });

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
            if hub.options.ingest_only {
                let transport = GrpcTransport {
                    hub: hub.clone(),
                    queue: queue_rx,
                    runtime,
                    waited_for_actors: false,
                };
                let result = ingest(transport, &opts);
                let _ = done_tx.send(());
                return result;
            }
            let transport = |_: EngineStart| GrpcTransport {
                hub: hub.clone(),
                queue: queue_rx,
                runtime,
                waited_for_actors: false,
            };
            let hooks = EngineHooks {
                observer: &*hub.metrics,
                checkpoint_seconds: Some(hub.options.checkpoint_seconds),
            };
            let result = run_engine(
                &hub.config,
                &opts,
                "serve",
                transport,
                &hooks,
                &mut std::io::stdout(),
            );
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
                return Err(LearnerError::Worker(TransportError(format!(
                    "the engine did not stop within {} s of the stop request",
                    ENGINE_STOP_GRACE.as_secs()
                ))));
            }
        }
        _ = &mut done_rx => {}
    }
    let result = engine.join().unwrap_or_else(|_| {
        Err(LearnerError::Worker(TransportError(
            "the engine thread panicked".into(),
        )))
    });
    if let Ok(summary) = &result
        && summary.env_steps >= config.train.total_steps
    {
        // Tell actors the run is over; give their streams a moment to drain.
        hub.weights.send_replace(Some(Arc::new(Published {
            pieces: vec![pb::WeightsChunk {
                incarnation: hub.incarnation,
                run_complete: true,
                ..Default::default()
            }],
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
