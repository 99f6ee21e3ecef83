//! `actor --connect`: a stateless actor. Everything it runs comes from the
//! learner's `Join`; it follows the weights stream, swaps weights only
//! between chunks (a version is applied once all its pieces arrived and the
//! checksum holds), collects chunks with batched inference (no autograd) and
//! pushes them. Any failure ends the session: the actor joins again with a
//! new run id after an exponential backoff with jitter, so a restarted
//! learner (new incarnation) is met with fresh weights before more chunks.
//! A refused handshake or token ends the actor with an error instead.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker, StalenessPolicy};
use dialnav_common::env::domain::Domain;
use dialnav_common::env::input::RunShape;
use dialnav_common::env::sim::Sim;
use dialnav_proto::MAX_MESSAGE_BYTES;
use dialnav_proto::auth::{AttachBearer, BearerToken, attach_bearer};
use dialnav_proto::join::{JoinAsk, JoinGrant, grant_from_wire, join_request};
use dialnav_proto::pb::{self, learner_client::LearnerClient};
use dialnav_proto::trajectory::{ChunkIds, push_reply_from_wire, trajectory_to_wire};
use dialnav_proto::weights::{WeightsAssembler, WeightsEvent, weights_request};
use prost::Message;
use rand::RngExt;
use tokio::sync::watch;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status};

pub use crate::ActorError;
use crate::metrics::ActorMetrics;

/// Deadline of a `Join`.
const JOIN_DEADLINE: Duration = Duration::from_secs(10);
/// Deadline of a `PushTrajectories` call (it waits while the learner's
/// queue is full).
const PUSH_DEADLINE: Duration = Duration::from_secs(300);

/// What `actor --connect` was given.
#[derive(Debug, Clone)]
pub struct ConnectOptions {
    /// The learner, e.g. `http://learner:50051`.
    pub url: String,
    /// Environments to run; `None`: the learner's `ppo.num_envs`.
    pub envs: Option<usize>,
    /// Seed of the environments and sampling; `None`: the learner assigns one.
    pub seed: Option<u64>,
    /// Bearer token to send.
    pub token: Option<BearerToken>,
    /// A name for the learner's logs.
    pub actor_id: String,
    /// First reconnect delay.
    pub backoff_base: Duration,
    /// Longest reconnect delay.
    pub backoff_max: Duration,
}

enum Failure {
    Retry(String),
    Fatal(ActorError),
}

fn retry(what: &str) -> impl FnOnce(Status) -> Failure + '_ {
    move |s| {
        if matches!(s.code(), Code::Unauthenticated | Code::PermissionDenied) {
            return Failure::Fatal(ActorError::Refused(format!("{what}: {}", s.message())));
        }
        Failure::Retry(format!("{what}: {:?}: {}", s.code(), s.message()))
    }
}

/// The newest complete weights the stream delivered, or how it ended.
#[derive(Debug, Clone)]
enum Latest {
    Nothing,
    Weights(PolicyVersion, Arc<FlatWeights>),
    Complete,
    Ended(String),
}

/// Exponential backoff with jitter: the k-th delay is uniform in
/// [½, 1] × min(max, base × 2^k).
#[derive(Debug)]
struct Backoff {
    base: Duration,
    max: Duration,
    attempt: u32,
}

impl Backoff {
    fn next(&mut self) -> Duration {
        let cap = self
            .base
            .saturating_mul(1u32 << self.attempt.min(16))
            .min(self.max);
        self.attempt += 1;
        cap.mul_f64(rand::rng().random_range(0.5..=1.0))
    }
}

/// Runs sessions until the learner says the run is complete (`Ok`), a
/// refusal (`Err`), or `shutdown`.
pub async fn run(
    opts: ConnectOptions,
    metrics: Arc<ActorMetrics>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ActorError> {
    let endpoint = Endpoint::from_shared(opts.url.clone())
        .map_err(|e| ActorError::Options(format!("--connect {}: {e}", opts.url)))?
        .connect_timeout(Duration::from_secs(5))
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(10))
        .keep_alive_while_idle(true)
        .tcp_nodelay(true);
    let mut backoff = Backoff {
        base: opts.backoff_base,
        max: opts.backoff_max,
        attempt: 0,
    };
    tokio::pin!(shutdown);
    loop {
        let mut progressed = false;
        let outcome = tokio::select! {
            o = session(&endpoint, &opts, &metrics, &mut progressed) => o,
            _ = &mut shutdown => {
                tracing::info!("stop requested");
                return Ok(());
            }
        };
        metrics.connected.set(0);
        match outcome {
            Ok(()) => {
                tracing::info!("the learner's run is complete");
                return Ok(());
            }
            Err(Failure::Fatal(e)) => return Err(e),
            Err(Failure::Retry(why)) => {
                if progressed {
                    backoff.attempt = 0;
                }
                let delay = backoff.next();
                metrics.reconnects.inc();
                tracing::warn!(%why, delay_ms = delay.as_millis() as u64, "session ended; reconnecting");
                tokio::select! {
                    _ = tokio::time::sleep(delay) => {}
                    _ = &mut shutdown => return Ok(()),
                }
            }
        }
    }
}

/// Opens the weights stream; the call (up to the response headers) has the
/// join's deadline.
async fn open_weights(
    client: &mut Client,
    run_id: u64,
) -> Result<tonic::Streaming<pb::WeightsChunk>, Status> {
    let call = client.weights(Request::new(weights_request(run_id)));
    match tokio::time::timeout(JOIN_DEADLINE, call).await {
        Ok(response) => Ok(response?.into_inner()),
        Err(_) => Err(Status::deadline_exceeded(format!(
            "Weights: no response within {} s",
            JOIN_DEADLINE.as_secs()
        ))),
    }
}

/// Follows the weights stream, publishing each complete version.
async fn follow_weights(
    mut stream: tonic::Streaming<pb::WeightsChunk>,
    incarnation: u64,
    tx: watch::Sender<Latest>,
) {
    let mut asm = WeightsAssembler::new(incarnation);
    let end = loop {
        let piece = match stream.message().await {
            Ok(Some(p)) => p,
            Ok(None) => break Latest::Ended("the learner ended the weights stream".into()),
            Err(s) => {
                break Latest::Ended(format!("weights stream: {:?}: {}", s.code(), s.message()));
            }
        };
        match asm.push(piece) {
            Ok(WeightsEvent::Version(version, weights)) => {
                tx.send_replace(Latest::Weights(version, Arc::new(weights)));
            }
            Ok(WeightsEvent::Pending) => {}
            Ok(WeightsEvent::RunComplete) => break Latest::Complete,
            Ok(WeightsEvent::Restarted) => {
                break Latest::Ended("the learner restarted (new incarnation)".into());
            }
            Err(e) => break Latest::Ended(format!("weights stream: {e}")),
        }
    };
    tx.send_replace(end);
}

/// A joined session: the client, the run id, the learner's grant and a
/// worker built from it.
struct Joined {
    client: Client,
    run_id: u64,
    grant: JoinGrant,
    worker: RolloutWorker,
}

/// Connects, joins and builds the worker the learner's answer describes.
async fn join_learner(endpoint: &Endpoint, opts: &ConnectOptions) -> Result<Joined, Failure> {
    let channel: Channel = endpoint
        .connect()
        .await
        .map_err(|e| Failure::Retry(format!("connect to {}: {e}", opts.url)))?;
    let mut client = LearnerClient::with_interceptor(channel, attach_bearer(opts.token.clone()))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let run_id: u64 = rand::random();
    let mut join = Request::new(join_request(&JoinAsk {
        actor_id: opts.actor_id.clone(),
        run_id,
        num_envs: opts.envs,
        seed: opts.seed,
    }));
    join.set_timeout(JOIN_DEADLINE);
    let r = match client.join(join).await {
        Ok(r) => r.into_inner(),
        Err(s)
            if matches!(
                s.code(),
                Code::FailedPrecondition | Code::InvalidArgument | Code::OutOfRange
            ) =>
        {
            return Err(Failure::Fatal(ActorError::Refused(format!(
                "Join: {}",
                s.message()
            ))));
        }
        Err(s) => return Err(retry("Join")(s)),
    };
    let incompatible = |m: String| Failure::Fatal(ActorError::Incompatible(m));
    let grant = grant_from_wire(r).map_err(|e| incompatible(e.to_string()))?;
    let domain = Domain::from_toml_str(&grant.domain_toml, "JoinResponse.domain_toml")
        .map_err(|e| incompatible(e.to_string()))?;
    let sim = Sim::new(Arc::new(domain), grant.env.clone(), "JoinResponse.env")
        .map_err(|e| incompatible(e.to_string()))?;
    let ours = RunShape::new(grant.shape.kind, &sim);
    if ours != grant.shape {
        return Err(incompatible(format!(
            "the learner's input/action sizes are {}/{}, this actor's simulator gives {}/{}",
            grant.shape.input_dim, grant.shape.num_actions, ours.input_dim, ours.num_actions
        )));
    }
    tch::set_num_threads(i32::try_from(grant.torch_threads).unwrap_or(i32::MAX));
    let worker = RolloutWorker::new(
        Arc::new(sim),
        grant.shape.kind,
        &grant.policy,
        grant.num_envs,
        grant.n_steps,
        grant.seed,
    );
    tracing::info!(
        run_id,
        incarnation = grant.incarnation,
        num_envs = grant.num_envs,
        seed = grant.seed,
        "joined"
    );
    Ok(Joined {
        client,
        run_id,
        grant,
        worker,
    })
}

async fn session(
    endpoint: &Endpoint,
    opts: &ConnectOptions,
    metrics: &ActorMetrics,
    progressed: &mut bool,
) -> Result<(), Failure> {
    let Joined {
        mut client,
        run_id,
        grant,
        worker,
    } = join_learner(endpoint, opts).await?;
    let mut worker = Some(worker);
    metrics.connected.set(1);

    let stream = open_weights(&mut client, run_id)
        .await
        .map_err(retry("Weights"))?;
    let (tx, mut latest) = watch::channel(Latest::Nothing);
    let follower = tokio::spawn(follow_weights(stream, grant.incarnation, tx));
    let ids = ChunkIds {
        run_id,
        incarnation: grant.incarnation,
    };
    let result = collect_and_push(
        &mut client,
        &mut latest,
        &mut worker,
        grant.staleness,
        ids,
        metrics,
        progressed,
    )
    .await;
    follower.abort();
    let _ = follower.await;
    result
}

/// The learner's client, with the token attached to every call.
type Client = LearnerClient<InterceptedService<Channel, AttachBearer>>;

async fn collect_and_push(
    client: &mut Client,
    latest: &mut watch::Receiver<Latest>,
    worker: &mut Option<RolloutWorker>,
    staleness: StalenessPolicy,
    ids: ChunkIds,
    metrics: &ActorMetrics,
    progressed: &mut bool,
) -> Result<(), Failure> {
    let mut applied: Option<PolicyVersion> = None;
    let mut last_pushed: Option<PolicyVersion> = None;
    let mut want_more = true;
    loop {
        // The newest complete version this chunk may use.
        let (version, weights) = loop {
            let current = latest.borrow_and_update().clone();
            match current {
                Latest::Complete => return Ok(()),
                Latest::Ended(why) => return Err(Failure::Retry(why)),
                Latest::Weights(v, w) => {
                    let fresh = match (staleness, last_pushed) {
                        (StalenessPolicy::Sync, Some(p)) if !want_more => v > p,
                        _ => true,
                    };
                    if fresh {
                        break (v, w);
                    }
                }
                Latest::Nothing => {}
            }
            if latest.changed().await.is_err() {
                return Err(Failure::Retry("the weights follower stopped".into()));
            }
        };
        let mut w = worker.take().expect("the worker is back after each chunk");
        if applied != Some(version) {
            w.set_weights(version, &weights)
                .map_err(|e| Failure::Fatal(ActorError::Incompatible(format!("weights: {e}"))))?;
            applied = Some(version);
            metrics.policy_version.set(version.0 as i64);
        }
        let (w, chunk, seconds) = tokio::task::spawn_blocking(move || {
            let start = Instant::now();
            let chunk = tch::no_grad(|| w.collect());
            (w, chunk, start.elapsed().as_secs_f64())
        })
        .await
        .map_err(|e| Failure::Retry(format!("rollout task: {e}")))?;
        *worker = Some(w);
        metrics.rollout_duration.observe(seconds);
        metrics.env_steps.inc_by(chunk.env_steps);
        metrics.episodes.inc_by(chunk.episodes.len() as u64);
        let msg = trajectory_to_wire(&chunk, ids, seconds);
        let bytes = msg.encoded_len() as u64;
        let mut push = Request::new(tokio_stream::once(msg));
        push.set_timeout(PUSH_DEADLINE);
        let outcome = push_reply_from_wire(
            client
                .push_trajectories(push)
                .await
                .map_err(retry("PushTrajectories"))?
                .into_inner(),
        );
        metrics.sent_bytes.inc_by(bytes);
        metrics.chunks_accepted.inc_by(outcome.chunks_accepted);
        metrics.chunks_stale.inc_by(outcome.chunks_stale);
        *progressed = true;
        want_more = outcome.wants_more;
        last_pushed = Some(chunk.policy_version);
    }
}

/// What `actor bench-push` measured: the learner's ingest of one real chunk
/// pushed over and over.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PushBenchReport {
    /// Concurrent push calls.
    pub streams: usize,
    /// Environments in the chunk.
    pub num_envs: u32,
    /// Environment steps in the chunk.
    pub chunk_env_steps: u64,
    /// Encoded size of the chunk.
    pub chunk_bytes: u64,
    /// Wire bytes per environment step (encoded trajectory only).
    pub bytes_per_env_step: f64,
    /// Seconds pushed.
    pub seconds: f64,
    /// Chunks the learner accepted.
    pub chunks_accepted: u64,
    /// Chunks the learner dropped as stale.
    pub chunks_stale: u64,
    /// Accepted environment steps per second.
    pub env_steps_per_second: f64,
}

/// Joins, collects one chunk with the learner's weights, then pushes it on
/// `streams` concurrent calls for `seconds` (run the learner with
/// `--ingest-only --mode async` to measure its ingest capacity).
pub async fn bench_push(
    opts: ConnectOptions,
    streams: usize,
    seconds: f64,
) -> Result<PushBenchReport, ActorError> {
    let endpoint = Endpoint::from_shared(opts.url.clone())
        .map_err(|e| ActorError::Options(format!("--connect {}: {e}", opts.url)))?;
    let failed = |f: Failure| match f {
        Failure::Fatal(e) => e,
        Failure::Retry(m) => ActorError::Refused(m),
    };
    let Joined {
        mut client,
        run_id,
        grant,
        mut worker,
    } = join_learner(&endpoint, &opts).await.map_err(failed)?;
    let stream = open_weights(&mut client, run_id)
        .await
        .map_err(|s| ActorError::Refused(s.message().to_owned()))?;
    let (tx, mut latest) = watch::channel(Latest::Nothing);
    let follower = tokio::spawn(follow_weights(stream, grant.incarnation, tx));
    let first = tokio::time::timeout(JOIN_DEADLINE, async {
        loop {
            if let Latest::Weights(v, w) = latest.borrow_and_update().clone() {
                return Some((v, w));
            }
            if latest.changed().await.is_err() {
                return None;
            }
        }
    });
    let Ok(Some((version, weights))) = first.await else {
        follower.abort();
        return Err(ActorError::Refused(format!(
            "Weights: no policy within {} s",
            JOIN_DEADLINE.as_secs()
        )));
    };
    follower.abort();
    let _ = follower.await;
    worker
        .set_weights(version, &weights)
        .map_err(|e| ActorError::Incompatible(format!("weights: {e}")))?;
    let chunk = tch::no_grad(|| worker.collect());
    let ids = ChunkIds {
        run_id,
        incarnation: grant.incarnation,
    };
    let msg = trajectory_to_wire(&chunk, ids, 0.0);
    let chunk_bytes = msg.encoded_len() as u64;
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..streams.max(1) {
        let (mut client, msg) = (client.clone(), msg.clone());
        tasks.push(tokio::spawn(async move {
            let (mut accepted, mut stale) = (0u64, 0u64);
            while Instant::now() < deadline {
                let mut push = Request::new(tokio_stream::once(msg.clone()));
                push.set_timeout(PUSH_DEADLINE);
                let outcome =
                    push_reply_from_wire(client.push_trajectories(push).await?.into_inner());
                accepted += outcome.chunks_accepted;
                stale += outcome.chunks_stale;
            }
            Ok::<_, Status>((accepted, stale))
        }));
    }
    let (mut accepted, mut stale) = (0, 0);
    for t in tasks {
        let (a, s) = t
            .await
            .map_err(|e| ActorError::Refused(e.to_string()))?
            .map_err(|s| ActorError::Refused(format!("PushTrajectories: {}", s.message())))?;
        accepted += a;
        stale += s;
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(PushBenchReport {
        streams: streams.max(1),
        num_envs: grant.num_envs as u32,
        chunk_env_steps: chunk.env_steps,
        chunk_bytes,
        bytes_per_env_step: chunk_bytes as f64 / chunk.env_steps as f64,
        seconds,
        chunks_accepted: accepted,
        chunks_stale: stale,
        env_steps_per_second: (accepted * chunk.env_steps) as f64 / seconds,
    })
}
