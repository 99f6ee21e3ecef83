//! The engine's side of `serve`: [`GrpcTransport`] publishes each policy
//! version to the weights streams and gathers batches of `ppo.num_envs`
//! environments from the queue the service fills, dropping chunks that aged
//! past the staleness bound while queued. A queued chunk is counted once,
//! at dequeue: accepted (trained on) or stale.

use std::sync::Arc;

use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk, WorkerSnapshot};
use dialnav_proto::weights::encode_weights;
use tokio::sync::mpsc;

use super::{Hub, Published};
use crate::engine::{Transport, TransportError};

/// The engine's side: publishes versions, gathers batches.
pub(super) struct GrpcTransport {
    pub(super) hub: Arc<Hub>,
    pub(super) queue: mpsc::Receiver<TrajectoryChunk>,
    pub(super) runtime: tokio::runtime::Handle,
    pub(super) waited_for_actors: bool,
}

impl Transport for GrpcTransport {
    fn publish(
        &mut self,
        version: PolicyVersion,
        weights: Arc<FlatWeights>,
    ) -> Result<(), TransportError> {
        let pieces = encode_weights(self.hub.incarnation, version, &weights);
        self.hub.intake().start_batch(version);
        self.hub.weights.send_replace(Some(Published::new(pieces)));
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
                    return Err(TransportError::QueueClosed);
                };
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
                batch.push(chunk);
            }
            Ok(Some(TrajectoryChunk::concat_envs(batch)))
        })
    }

    fn snapshot(&mut self) -> Result<Option<WorkerSnapshot>, TransportError> {
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use dialnav_common::agent::rollout::{RolloutWorker, StalenessPolicy};
    use dialnav_common::env::input::{InputKind, RunShape};
    use dialnav_common::env::sim::Sim;

    use super::*;
    use crate::config::RunConfig;
    use crate::engine::RunOptions;
    use crate::metrics::LearnerMetrics;
    use crate::serve::ServeOptions;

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
            resume: false,
            overwrite: false,
            domain_toml: String::new(),
            device: tch::Device::Cpu,
        };
        let shape = RunShape::new(InputKind::Joint, &Sim::paper());
        let metrics = Arc::new(LearnerMetrics::new());
        let (hub, queue) = Hub::new(&config, &opts, &options, shape, metrics.clone());
        // Accepted at push while versions 0 and 2 were within the lag …
        for v in [0, 2, 2] {
            hub.queue
                .try_send(chunk(&config, v))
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
        };
        let batch = t.next_chunk().unwrap().expect("a batch");
        assert_eq!(batch.num_envs, 2);
        assert_eq!(batch.policy_version, PolicyVersion(2));
        assert_eq!(metrics.stale_chunks.get(), 1, "the aged chunk, once");
        assert_eq!(metrics.accepted_chunks.get(), 2, "only the trained-on ones");
    }
}
