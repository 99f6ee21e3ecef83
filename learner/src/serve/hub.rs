//! The state the service handlers and the engine's transport share: the
//! run's shape and limits, the intake, the published weights, the queue
//! between service and engine, and the stop signals.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use dialnav_common::agent::rollout::{StalenessPolicy, TrajectoryChunk};
use dialnav_common::env::input::RunShape;
use dialnav_common::env::seeds::{SlotGroup, mix64};
use dialnav_proto::MAX_MESSAGE_BYTES;
use dialnav_proto::metrics_http::Watchdog;
use dialnav_proto::pb;
use dialnav_proto::trajectory::{ChunkSpec, decoded_chunk_bytes};
use dialnav_proto::weights::is_run_complete;
use tokio::sync::{mpsc, watch};

use crate::run::engine::RunOptions;
use crate::serve::intake::Intake;
use crate::serve::metrics::LearnerMetrics;
use crate::serve::options::ServeOptions;
use crate::train::config::RunConfig;

/// Most environments one actor may run (one chunk's `num_envs`).
pub const MAX_ACTOR_ENVS: usize = dialnav_proto::join::MAX_GRANT_ENVS;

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
            config.policy.hidden as usize,
        ) <= MAX_MESSAGE_BYTES
    };
    (1..=MAX_ACTOR_ENVS).rev().find(|&b| fits(b)).unwrap_or(1)
}

/// How long a joined actor has to open its weights stream before its env
/// slots go back to the pool (the actor's own deadline for that call).
pub(crate) const JOIN_GRACE: Duration = Duration::from_secs(10);

/// One policy version, encoded once for every stream.
#[derive(Debug)]
pub(crate) struct Published {
    pub(crate) pieces: Vec<pb::WeightsChunk>,
    /// The pieces say the run is complete (streams end after them).
    pub(crate) complete: bool,
}

impl Published {
    /// `pieces`, published once for every stream.
    pub(crate) fn new(pieces: Vec<pb::WeightsChunk>) -> Arc<Published> {
        let complete = is_run_complete(&pieces);
        Arc::new(Published { pieces, complete })
    }
}

/// A chunk the service accepted, on its way to the engine.
#[derive(Debug)]
pub(crate) struct Queued {
    /// Sync mode: the chunk's slot group.
    pub(crate) group: Option<SlotGroup>,
    pub(crate) chunk: TrajectoryChunk,
}

/// State shared by the service handlers and the engine's transport.
pub(crate) struct Hub {
    pub(crate) config: RunConfig,
    /// Sync mode: the run seed of the env slots' streams (the run's seed;
    /// a resumed run's is derived from it and the incarnation, so it plays
    /// new episodes).
    pub(crate) slot_seed: u64,
    pub(crate) domain_toml: String,
    pub(crate) shape: RunShape,
    pub(crate) spec: ChunkSpec,
    pub(crate) incarnation: u64,
    pub(crate) resumed: bool,
    pub(crate) options: ServeOptions,
    pub(crate) metrics: Arc<LearnerMetrics>,
    pub(crate) intake: Mutex<Intake>,
    pub(crate) weights: watch::Sender<Option<Arc<Published>>>,
    pub(crate) connected: watch::Sender<usize>,
    /// The engine should stop (checkpoint and return).
    pub(crate) engine_stop: watch::Sender<bool>,
    /// Streams and servers should end.
    pub(crate) server_stop: watch::Sender<bool>,
    pub(crate) queue: mpsc::Sender<Queued>,
    /// Bumped whenever the slot table changes (weights streams then send
    /// their actor's new assignment).
    pub(crate) slot_epoch: watch::Sender<u64>,
    /// Busy while the engine works between batches (`/healthz`).
    pub(crate) watchdog: Arc<Watchdog>,
}

impl Hub {
    /// The hub of a run of `shape`, and the receiving end of its queue.
    pub(crate) fn new(
        config: &RunConfig,
        opts: &RunOptions,
        options: &ServeOptions,
        shape: RunShape,
        metrics: Arc<LearnerMetrics>,
    ) -> (Arc<Hub>, mpsc::Receiver<Queued>) {
        let (queue, queue_rx) = mpsc::channel(options.queue_chunks.max(1));
        let incarnation: u64 = rand::random();
        let sync = options.staleness == StalenessPolicy::Sync;
        metrics
            .env_slots
            .set(if sync { config.ppo.num_envs as i64 } else { 0 });
        let hub = Hub {
            slot_seed: if opts.resume.is_some() {
                mix64(config.train.seed ^ mix64(incarnation))
            } else {
                config.train.seed
            },
            domain_toml: opts.domain_toml.clone(),
            shape,
            spec: ChunkSpec {
                obs_dim: shape.input_dim,
                num_actions: shape.num_actions,
                n_steps: config.ppo.n_steps,
                hidden: config.policy.hidden as usize,
                max_envs: max_actor_envs(config, shape),
                max_steps: config.env.max_steps,
            },
            incarnation,
            resumed: opts.resume.is_some(),
            metrics,
            intake: Mutex::new(Intake::new(options.staleness, config.ppo.num_envs)),
            weights: watch::channel(None).0,
            connected: watch::channel(0).0,
            engine_stop: watch::channel(false).0,
            server_stop: watch::channel(false).0,
            queue,
            slot_epoch: watch::channel(0).0,
            watchdog: Arc::new(Watchdog::new(options.stall_timeout)),
            options: options.clone(),
            config: config.clone(),
        };
        (Arc::new(hub), queue_rx)
    }

    pub(crate) fn intake(&self) -> std::sync::MutexGuard<'_, Intake> {
        self.intake.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// After a change of the slot table: the gauges follow it and the
    /// weights streams are told (they send their actor's assignment if it
    /// changed).
    pub(crate) fn slots_changed(&self, intake: &Intake) {
        let Some(t) = intake.slots() else {
            return;
        };
        let m = &self.metrics;
        m.assigned_slots.set(t.assigned_slots() as i64);
        m.idle_actors.set(t.idle_actors() as i64);
        m.slot_reassignments
            .inc_by(t.reassignments().saturating_sub(m.slot_reassignments.get()));
        self.slot_epoch.send_modify(|e| *e += 1);
    }
}
