//! `actor --connect`: a stateless actor. Everything it runs comes from the
//! learner's `Join`; it follows the weights stream, swaps weights only
//! between chunks (a version is applied once all its pieces arrived and the
//! checksum holds), collects chunks with batched inference (no autograd) and
//! pushes them. In sync mode it runs one rollout worker per slot group it
//! holds (its assignment arrives at the join and on the weights stream),
//! collects one chunk per group and version, then waits for the next
//! version; holding no group, it waits idle. In async mode it runs one
//! worker and pushes chunk after chunk with the newest weights. Any failure ends the session: the actor joins again with a
//! new run id after an exponential backoff with jitter, so a restarted
//! learner (new incarnation) is met with fresh weights before more chunks.
//! A refused handshake or token ends the actor with an error instead.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{HeldGroup, PolicyVersion, RolloutWorker, TrajectoryChunk};
use dialnav_common::env::domain::Domain;
use dialnav_common::env::input::RunShape;
use dialnav_common::env::seeds::SlotGroup;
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
    /// TLS to the learner (for an `https://` URL).
    pub tls: Option<tonic::transport::ClientTlsConfig>,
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

/// What the weights stream delivered so far: the newest complete weights,
/// the newest slot assignment (sync mode), or how it ended.
#[derive(Debug, Clone, Default)]
struct Feed {
    weights: Option<(PolicyVersion, Arc<FlatWeights>)>,
    held: Option<Vec<HeldGroup>>,
    end: Option<StreamEnd>,
}

/// How the weights stream ended.
#[derive(Debug, Clone)]
enum StreamEnd {
    /// The learner's run is complete.
    Complete,
    /// Anything else: join again.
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
    let endpoint = endpoint(&opts)?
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

/// The learner's endpoint, with TLS where the options ask for it.
fn endpoint(opts: &ConnectOptions) -> Result<Endpoint, ActorError> {
    let mut endpoint = Endpoint::from_shared(opts.url.clone())
        .map_err(|e| ActorError::Options(format!("--connect {}: {e}", opts.url)))?;
    if let Some(tls) = &opts.tls {
        endpoint = endpoint.tls_config(tls.clone()).map_err(|e| {
            ActorError::Options(format!(
                "--connect {}: {}",
                opts.url,
                dialnav_proto::tls::error_chain(&e)
            ))
        })?;
    }
    Ok(endpoint)
}

/// Opens the weights stream; the call (up to the response headers) has the
/// join's deadline.
async fn open_weights(
    client: &mut Client,
    run_id: u64,
) -> Result<tonic::Streaming<pb::WeightsUpdate>, Status> {
    let call = client.weights(Request::new(weights_request(run_id)));
    match tokio::time::timeout(JOIN_DEADLINE, call).await {
        Ok(response) => Ok(response?.into_inner()),
        Err(_) => Err(Status::deadline_exceeded(format!(
            "Weights: no response within {} s",
            JOIN_DEADLINE.as_secs()
        ))),
    }
}

/// Follows the weights stream, publishing each complete version and each
/// assignment in the order they came.
async fn follow_weights(
    mut stream: tonic::Streaming<pb::WeightsUpdate>,
    incarnation: u64,
    env_slots: Option<usize>,
    tx: watch::Sender<Feed>,
) {
    let mut asm = WeightsAssembler::new(incarnation, env_slots);
    let end = loop {
        let update = match stream.message().await {
            Ok(Some(u)) => u,
            Ok(None) => break StreamEnd::Ended("the learner ended the weights stream".into()),
            Err(s) => {
                break StreamEnd::Ended(format!("weights stream: {:?}: {}", s.code(), s.message()));
            }
        };
        match asm.push_update(update) {
            Ok(WeightsEvent::Version(version, weights)) => {
                tx.send_modify(|f| f.weights = Some((version, Arc::new(weights))));
            }
            Ok(WeightsEvent::Assignment(held)) => {
                tx.send_modify(|f| f.held = Some(held));
            }
            Ok(WeightsEvent::Pending) => {}
            Ok(WeightsEvent::RunComplete) => break StreamEnd::Complete,
            Ok(WeightsEvent::Restarted) => {
                break StreamEnd::Ended("the learner restarted (new incarnation)".into());
            }
            Err(e) => break StreamEnd::Ended(format!("weights stream: {e}")),
        }
    };
    tx.send_modify(|f| f.end = Some(end));
}

/// A joined session: the client, the run id, the learner's grant and the
/// simulator built from it.
struct Joined {
    client: Client,
    run_id: u64,
    grant: JoinGrant,
    sim: Arc<Sim>,
}

/// Connects, joins and builds the simulator the learner's answer describes.
async fn join_learner(endpoint: &Endpoint, opts: &ConnectOptions) -> Result<Joined, Failure> {
    let channel: Channel = endpoint.connect().await.map_err(|e| {
        Failure::Retry(format!(
            "connect to {}: {}",
            opts.url,
            dialnav_proto::tls::error_chain(&e)
        ))
    })?;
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
    match &grant.slots {
        Some(s) => tracing::info!(
            run_id,
            incarnation = grant.incarnation,
            env_slots = s.env_slots,
            slots = s.held.iter().map(|h| h.group.count).sum::<usize>(),
            idle = s.held.is_empty(),
            "joined (sync mode: env slots)"
        ),
        None => tracing::info!(
            run_id,
            incarnation = grant.incarnation,
            num_envs = grant.num_envs,
            seed = grant.seed,
            "joined"
        ),
    }
    Ok(Joined {
        client,
        run_id,
        grant,
        sim: Arc::new(sim),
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
        sim,
    } = join_learner(endpoint, opts).await?;
    metrics.connected.set(1);

    let stream = open_weights(&mut client, run_id)
        .await
        .map_err(retry("Weights"))?;
    let env_slots = grant.slots.as_ref().map(|s| s.env_slots);
    let (tx, mut feed) = watch::channel(Feed {
        held: grant.slots.as_ref().map(|s| s.held.clone()),
        ..Feed::default()
    });
    let follower = tokio::spawn(follow_weights(stream, grant.incarnation, env_slots, tx));
    let mut session = Session {
        client,
        run_id,
        grant,
        sim,
        metrics,
        progressed,
    };
    let result = match session.grant.slots {
        Some(_) => session.collect_slots(&mut feed).await,
        None => session.collect_async(&mut feed).await,
    };
    // A push refused because the learner just finished the run (its queue
    // closes as the engine ends, a moment before the run-complete marker
    // goes out on the weights stream): the stream's end decides.
    let result = match result {
        Err(Failure::Retry(why)) if completes_within(&mut feed, COMPLETION_GRACE).await => {
            tracing::debug!(%why, "the session ended as the run completed");
            Ok(())
        }
        other => other,
    };
    follower.abort();
    let _ = follower.await;
    result
}

/// How long a session that failed waits for the weights stream to say
/// whether the run is complete (the learner keeps its servers up for up to
/// 2 s after the marker, for its actors to hear it).
const COMPLETION_GRACE: Duration = Duration::from_secs(2);

/// The weights stream ends with the run-complete marker within `grace`
/// (`false` as soon as it ends otherwise, or when `grace` passes).
async fn completes_within(feed: &mut watch::Receiver<Feed>, grace: Duration) -> bool {
    let ended = tokio::time::timeout(grace, async {
        loop {
            if let Some(end) = &feed.borrow_and_update().end {
                return matches!(end, StreamEnd::Complete);
            }
            if feed.changed().await.is_err() {
                return false;
            }
        }
    });
    ended.await.unwrap_or(false)
}

/// The learner's client, with the token attached to every call.
type Client = LearnerClient<InterceptedService<Channel, AttachBearer>>;

/// The rollout worker the grant describes for `group`: its env slots in sync
/// mode, or (async mode) `SlotGroup::first_run(num_envs)` of the actor's own
/// seed.
fn grant_worker(sim: &Arc<Sim>, grant: &JoinGrant, group: SlotGroup) -> RolloutWorker {
    RolloutWorker::for_slots(
        sim.clone(),
        grant.shape.kind,
        &grant.policy,
        group,
        grant.n_steps,
        grant.seed,
    )
}

/// A rollout worker with the policy version it has loaded.
struct Loaded {
    worker: RolloutWorker,
    version: Option<PolicyVersion>,
}

/// One joined session's collecting and pushing.
struct Session<'a> {
    client: Client,
    run_id: u64,
    grant: JoinGrant,
    sim: Arc<Sim>,
    metrics: &'a ActorMetrics,
    progressed: &'a mut bool,
}

/// Waits for the next feed that `ready` finds work in; the stream's end
/// ends the wait.
async fn next_work<T>(
    feed: &mut watch::Receiver<Feed>,
    mut ready: impl FnMut(&Feed) -> Option<T>,
) -> Result<Option<T>, Failure> {
    loop {
        let current = feed.borrow_and_update().clone();
        match current.end {
            Some(StreamEnd::Complete) => return Ok(None),
            Some(StreamEnd::Ended(why)) => return Err(Failure::Retry(why)),
            None => {}
        }
        if let Some(work) = ready(&current) {
            return Ok(Some(work));
        }
        if feed.changed().await.is_err() {
            return Err(Failure::Retry("the weights follower stopped".into()));
        }
    }
}

impl Session<'_> {
    /// Sync mode: for each version, one chunk per held group (in slot
    /// order) whose `from` version has come; then wait for the next version
    /// or a new assignment.
    async fn collect_slots(&mut self, feed: &mut watch::Receiver<Feed>) -> Result<(), Failure> {
        let mut workers: BTreeMap<SlotGroup, Loaded> = BTreeMap::new();
        // Groups pushed for `pushed_version`.
        let mut pushed: Vec<SlotGroup> = Vec::new();
        let mut pushed_version = None;
        loop {
            let work = next_work(feed, |f| {
                let (v, w) = f.weights.clone()?;
                let held = f.held.as_ref()?;
                let done: &[SlotGroup] = if pushed_version == Some(v) {
                    &pushed
                } else {
                    &[]
                };
                let group = held
                    .iter()
                    .find(|h| h.from <= v && !done.contains(&h.group))?
                    .group;
                Some((v, w, group, held.clone()))
            })
            .await?;
            let Some((version, weights, group, held)) = work else {
                return Ok(());
            };
            // Workers of groups no longer held go (their episodes end there).
            workers.retain(|g, _| held.iter().any(|h| h.group == *g));
            if pushed_version != Some(version) {
                pushed.clear();
                pushed_version = Some(version);
            }
            let loaded = workers.remove(&group).unwrap_or_else(|| Loaded {
                worker: grant_worker(&self.sim, &self.grant, group),
                version: None,
            });
            let (loaded, chunk, seconds) = self.collect(loaded, version, &weights).await?;
            workers.insert(group, loaded);
            self.push(&chunk, Some(group), seconds).await?;
            pushed.push(group);
        }
    }

    /// Async mode: chunk after chunk with the newest weights.
    async fn collect_async(&mut self, feed: &mut watch::Receiver<Feed>) -> Result<(), Failure> {
        let mut loaded = Loaded {
            worker: grant_worker(
                &self.sim,
                &self.grant,
                SlotGroup::first_run(self.grant.num_envs),
            ),
            version: None,
        };
        loop {
            let Some((version, weights)) = next_work(feed, |f| f.weights.clone()).await? else {
                return Ok(());
            };
            let (l, chunk, seconds) = self.collect(loaded, version, &weights).await?;
            loaded = l;
            self.push(&chunk, None, seconds).await?;
        }
    }

    /// One chunk with `version`'s weights (loaded first where the worker
    /// has another), on a blocking thread.
    async fn collect(
        &self,
        mut loaded: Loaded,
        version: PolicyVersion,
        weights: &FlatWeights,
    ) -> Result<(Loaded, TrajectoryChunk, f64), Failure> {
        if loaded.version != Some(version) {
            loaded
                .worker
                .set_weights(version, weights)
                .map_err(|e| Failure::Fatal(ActorError::Incompatible(format!("weights: {e}"))))?;
            loaded.version = Some(version);
            self.metrics.policy_version.set(version.0 as i64);
        }
        self.metrics.rollout_watchdog.busy();
        let collected = tokio::task::spawn_blocking(move || {
            let start = Instant::now();
            let chunk = tch::no_grad(|| loaded.worker.collect());
            (loaded, chunk, start.elapsed().as_secs_f64())
        })
        .await;
        self.metrics.rollout_watchdog.idle();
        let (loaded, chunk, seconds) =
            collected.map_err(|e| Failure::Retry(format!("rollout task: {e}")))?;
        self.metrics.rollout_duration.observe(seconds);
        self.metrics.env_steps.inc_by(chunk.env_steps);
        self.metrics.episodes.inc_by(chunk.episodes.len() as u64);
        Ok((loaded, chunk, seconds))
    }

    /// Pushes one chunk (of `group` in sync mode).
    async fn push(
        &mut self,
        chunk: &TrajectoryChunk,
        group: Option<SlotGroup>,
        seconds: f64,
    ) -> Result<(), Failure> {
        let ids = ChunkIds {
            run_id: self.run_id,
            incarnation: self.grant.incarnation,
            group,
        };
        let msg = trajectory_to_wire(chunk, ids, seconds);
        let bytes = msg.encoded_len() as u64;
        let mut push = Request::new(tokio_stream::once(msg));
        push.set_timeout(PUSH_DEADLINE);
        let outcome = push_reply_from_wire(
            self.client
                .push_trajectories(push)
                .await
                .map_err(retry("PushTrajectories"))?
                .into_inner(),
        );
        self.metrics.sent_bytes.inc_by(bytes);
        self.metrics.chunks_accepted.inc_by(outcome.chunks_accepted);
        self.metrics.chunks_stale.inc_by(outcome.chunks_stale);
        *self.progressed = true;
        Ok(())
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
    let endpoint = endpoint(&opts)?;
    let failed = |f: Failure| match f {
        Failure::Fatal(e) => e,
        Failure::Retry(m) => ActorError::Refused(m),
    };
    let Joined {
        mut client,
        run_id,
        grant,
        sim,
    } = join_learner(&endpoint, &opts).await.map_err(failed)?;
    if grant.slots.is_some() {
        return Err(ActorError::Options(
            "bench-push needs a learner in async mode (learner serve --ingest-only --mode async): in sync mode each env slot delivers one chunk per version".into(),
        ));
    }
    let mut worker = grant_worker(&sim, &grant, SlotGroup::first_run(grant.num_envs));
    let stream = open_weights(&mut client, run_id)
        .await
        .map_err(|s| ActorError::Refused(s.message().to_owned()))?;
    let (tx, mut feed) = watch::channel(Feed::default());
    let follower = tokio::spawn(follow_weights(stream, grant.incarnation, None, tx));
    let first = tokio::time::timeout(JOIN_DEADLINE, async {
        loop {
            if let Some((v, w)) = feed.borrow_and_update().weights.clone() {
                return Some((v, w));
            }
            if feed.changed().await.is_err() {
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
        group: None,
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
