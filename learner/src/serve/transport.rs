//! The engine's side of `serve`: [`GrpcTransport`] publishes each policy
//! version to the weights streams and gathers batches of `ppo.num_envs`
//! environments from the queue the service fills, dropping chunks that aged
//! past the staleness bound while queued.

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
        self.hub.weights.send_replace(Some(Arc::new(Published {
            pieces,
            complete: false,
        })));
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
                let lag = hub.intake().lag_at_dequeue(chunk.policy_version);
                let Some(lag) = lag else {
                    hub.metrics.stale_chunks.inc();
                    continue;
                };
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
