//! The engine's narrow interface to its rollout workers, and how it fails.
//! Local mode's worker thread and serve's gRPC intake both implement it;
//! the engine never learns which one it has.

use std::sync::Arc;

use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{
    PolicyVersion, RolloutError, TrajectoryChunk, WorkerSnapshot,
};

/// Why the transport failed.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The rollout worker's thread ended.
    #[error("rollout transport: the rollout worker stopped")]
    WorkerStopped,
    /// The rollout worker refused what it was given.
    #[error("rollout transport: {0}")]
    Worker(#[from] RolloutError),
    /// The worker answered with something else than was asked for.
    #[error("rollout transport: expected {expected}")]
    OutOfTurn {
        /// What was asked for.
        expected: &'static str,
    },
    /// The queue between the service and the engine closed.
    #[error("rollout transport: the chunk queue closed")]
    QueueClosed,
}

/// The engine's narrow interface to its rollout workers.
pub trait Transport {
    /// Makes `weights` the policy the workers act with from their next chunk.
    fn publish(
        &mut self,
        version: PolicyVersion,
        weights: Arc<FlatWeights>,
    ) -> Result<(), TransportError>;
    /// The next rollout batch for an update, or `None` when the run should
    /// stop now (a shutdown request: the engine checkpoints and returns).
    fn next_chunk(&mut self) -> Result<Option<TrajectoryChunk>, TransportError>;
    /// The workers' state, when the transport can give it (local mode), for
    /// an exact resume.
    fn snapshot(&mut self) -> Result<Option<WorkerSnapshot>, TransportError>;
}
