//! The engine's side of `serve`: [`GrpcTransport`] publishes each policy
//! version to the weights streams and gathers batches of `ppo.num_envs`
//! environments from the queue the service fills, dropping chunks that aged
//! past the staleness bound while queued. A queued chunk is counted once,
//! at dequeue: accepted (trained on) or stale. In sync mode a batch is one
//! chunk per slot group, in slot order, and while it gathers the transport
//! tends the slot table: silent joins expire, and slots left free for
//! `slot_wait` go to the actors present.

use std::sync::Arc;
use std::time::{Duration, Instant};

use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk, WorkerSnapshot};
use dialnav_proto::weights::encode_weights;
use tokio::sync::mpsc;

use crate::run::transport::{Transport, TransportError};
use crate::serve::hub::{Hub, JOIN_GRACE, Published, Queued};

/// How often the slot table is tended while a batch gathers.
const SLOT_TICK: Duration = Duration::from_millis(250);

/// The engine's side: publishes versions, gathers batches.
pub(super) struct GrpcTransport {
    pub(super) hub: Arc<Hub>,
    pub(super) queue: mpsc::Receiver<Queued>,
    pub(super) runtime: tokio::runtime::Handle,
    pub(super) waited_for_actors: bool,
    /// Sync mode: since when some env slots have had no holder.
    pub(super) free_since: Option<Instant>,
}

/// Sync mode: expires silent joins, and after `slot_wait` of free slots
/// gives them to the actors present (counted as reassignments where they
/// had a holder before).
fn tend_slots(hub: &Hub, free_since: &mut Option<Instant>) {
    let mut intake = hub.intake();
    let Some(t) = intake.slots_mut() else {
        return;
    };
    let now = Instant::now();
    let expired = t.expire_silent(now, JOIN_GRACE);
    for run_id in &expired {
        tracing::warn!(
            run_id,
            "actor joined but never opened its weights stream; its env slots are free"
        );
    }
    let mut changed = !expired.is_empty();
    if t.free_slots() == 0 {
        *free_since = None;
    } else {
        let since = *free_since.get_or_insert(now);
        if now.duration_since(since) >= hub.options.slot_wait && t.assign_orphans() {
            tracing::info!(
                free = t.free_slots(),
                "env slots free for the slot wait: the actors present took them over"
            );
            changed = true;
            *free_since = None;
        }
    }
    if changed {
        hub.slots_changed(&intake);
    }
}

impl Transport for GrpcTransport {
    fn publish(
        &mut self,
        version: PolicyVersion,
        weights: Arc<FlatWeights>,
    ) -> Result<(), TransportError> {
        let pieces = encode_weights(self.hub.incarnation, version, &weights);
        {
            // The slot table moves to the new version (and may hand groups
            // on) before the weights go out: each stream sends its actor's
            // new assignment ahead of the pieces.
            let mut intake = self.hub.intake();
            intake.start_batch(version);
            self.hub.slots_changed(&intake);
        }
        self.hub.weights.send_replace(Some(Published::new(pieces)));
        Ok(())
    }

    fn next_chunk(&mut self) -> Result<Option<TrajectoryChunk>, TransportError> {
        // Between two calls the engine works (update, evaluation,
        // checkpoint); here it waits, which is never a stall.
        self.hub.watchdog.idle();
        let batch = self.gather();
        if matches!(batch, Ok(Some(_))) {
            self.hub.watchdog.busy();
        }
        batch
    }

    fn snapshot(&mut self) -> Result<Option<WorkerSnapshot>, TransportError> {
        Ok(None)
    }
}

impl GrpcTransport {
    /// The next batch: `ppo.num_envs` environments of accepted chunks (in
    /// slot order in sync mode), or `None` when the engine should stop.
    fn gather(&mut self) -> Result<Option<TrajectoryChunk>, TransportError> {
        let hub = self.hub.clone();
        let mut stop = hub.engine_stop.subscribe();
        let need = hub.config.ppo.num_envs;
        let first = !self.waited_for_actors;
        self.waited_for_actors = true;
        let queue = &mut self.queue;
        let free_since = &mut self.free_since;
        self.runtime.block_on(async move {
            if first && hub.options.min_actors > 0 {
                let mut connected = hub.connected.subscribe();
                let min = hub.options.min_actors;
                tokio::select! {
                    _ = connected.wait_for(|n| *n >= min) => {}
                    _ = stop.wait_for(|s| *s) => return Ok(None),
                }
            }
            let mut batch: Vec<Queued> = Vec::new();
            let mut envs = 0;
            let mut tick = tokio::time::interval(SLOT_TICK);
            while envs < need {
                let queued = tokio::select! {
                    q = queue.recv() => q,
                    _ = tick.tick() => {
                        tend_slots(&hub, free_since);
                        continue;
                    }
                    _ = stop.wait_for(|s| *s) => return Ok(None),
                };
                let Some(queued) = queued else {
                    return Err(TransportError::QueueClosed);
                };
                let chunk = &queued.chunk;
                // Each chunk is counted once, here: trained on, or aged past
                // the staleness bound while it was queued (async mode).
                let lag = hub.intake().lag_at_dequeue(chunk.policy_version);
                let Some(lag) = lag else {
                    hub.metrics.stale_chunks.inc();
                    continue;
                };
                hub.metrics.accepted_chunks.inc();
                // The lag the update sees: versions between the chunk's
                // behaviour policy and the one being trained.
                hub.metrics.policy_lag.observe(lag as f64);
                envs += chunk.num_envs;
                batch.push(queued);
            }
            // Sync mode: the groups in slot order, so the batch does not
            // depend on which chunk arrived first.
            batch.sort_by_key(|q| q.group.map(|g| g.first));
            Ok(Some(TrajectoryChunk::concat_envs(
                batch.into_iter().map(|q| q.chunk).collect(),
            )))
        })
    }
}

#[cfg(test)]
mod tests {
    use dialnav_common::agent::rollout::{RolloutWorker, StalenessPolicy};
    use dialnav_common::env::input::{InputKind, RunShape};
    use dialnav_common::env::sim::Sim;

    use super::*;
    use crate::run::engine::RunOptions;
    use crate::serve::metrics::LearnerMetrics;
    use crate::serve::options::ServeOptions;
    use crate::train::config::RunConfig;

    /// A one-environment chunk of `config`'s shape, as of `version`.
    fn chunk(config: &RunConfig, version: u64) -> TrajectoryChunk {
        let sim = Arc::new(Sim::paper());
        let mut w = RolloutWorker::new(
            sim,
            InputKind::Joint,
            &config.policy,
            1,
            config.ppo.n_steps,
            version,
        );
        let mut c = w.collect();
        c.policy_version = PolicyVersion(version);
        c
    }

    #[test]
    fn a_chunk_that_ages_in_the_queue_is_counted_once_as_stale() {
        let mut config = RunConfig::default();
        config.ppo.num_envs = 2;
        config.ppo.n_steps = 4;
        let options = ServeOptions {
            staleness: StalenessPolicy::Async { max_policy_lag: 1 },
            min_actors: 0,
            ..ServeOptions::default()
        };
        let opts = RunOptions {
            run_dir: "unused".into(),
            resume: None,
            overwrite: false,
            domain_toml: String::new(),
            device: tch::Device::Cpu,
            init_from: None,
        };
        let shape = RunShape::new(InputKind::Joint, &Sim::paper());
        let metrics = Arc::new(LearnerMetrics::new());
        let (hub, queue) = Hub::new(&config, &opts, &options, shape, metrics.clone());
        // Accepted at push while versions 0 and 2 were within the lag …
        for v in [0, 2, 2] {
            hub.queue
                .try_send(Queued {
                    group: None,
                    chunk: chunk(&config, v),
                })
                .expect("room in the queue");
        }
        // … and the learner moved on to version 2 while they were queued.
        hub.intake().start_batch(PolicyVersion(2));
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let mut t = GrpcTransport {
            hub,
            queue,
            runtime: runtime.handle().clone(),
            waited_for_actors: false,
            free_since: None,
        };
        let batch = t.next_chunk().unwrap().expect("a batch");
        assert_eq!(batch.num_envs, 2);
        assert_eq!(batch.policy_version, PolicyVersion(2));
        assert_eq!(metrics.stale_chunks.get(), 1, "the aged chunk, once");
        assert_eq!(metrics.accepted_chunks.get(), 2, "only the trained-on ones");
    }
}
