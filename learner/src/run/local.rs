//! Local mode: one process, the engine on the calling thread and one
//! rollout worker on its own thread, talking through in-process channels —
//! the [`Transport`] the distributed mode implements over gRPC. Sync: each
//! rollout is collected with the current policy version, so a run with a
//! fixed seed is reproducible. A [`StopRequest`] (SIGTERM or Ctrl-C, in
//! `learner local`) ends the run at the next update boundary with a final
//! checkpoint, from which `--resume` goes on exactly.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;

use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{
    PolicyVersion, RolloutError, RolloutWorker, TrajectoryChunk, WorkerSnapshot,
};

use crate::run::engine::{EngineHooks, EngineStart, NoObserver, RunOptions, run_engine};
use crate::run::error::LearnerError;
use crate::run::run_dir::Summary;
use crate::run::transport::{Transport, TransportError};
use crate::train::config::RunConfig;

enum ToWorker {
    Weights(PolicyVersion, Arc<FlatWeights>),
    Snapshot,
}

enum FromWorker {
    Chunk(Box<TrajectoryChunk>),
    Snapshot(Box<WorkerSnapshot>),
    Failed(RolloutError),
}

/// A request that a local run stop: set from another thread (the signal
/// watcher), read by the transport before it hands the worker a policy.
#[derive(Debug, Clone, Default)]
pub struct StopRequest(Arc<AtomicBool>);

impl StopRequest {
    /// No stop requested yet.
    pub fn new() -> StopRequest {
        StopRequest::default()
    }

    /// Asks the run to stop at its next update boundary.
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn is_requested(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// One rollout worker on its own thread.
pub struct LocalTransport {
    to: Option<Sender<ToWorker>>,
    from: Receiver<FromWorker>,
    thread: Option<JoinHandle<()>>,
    stop: StopRequest,
    /// A stop was seen at `publish`: the worker was given nothing to
    /// collect, so its state is the last chunk's end, which the engine's
    /// final checkpoint records.
    stopping: bool,
}

impl LocalTransport {
    /// Starts the worker thread with a worker built (on that thread) by
    /// `make`; `stop` ends the run at the next [`Transport::publish`].
    pub fn spawn(
        make: impl FnOnce() -> Result<RolloutWorker, RolloutError> + Send + 'static,
        stop: StopRequest,
    ) -> LocalTransport {
        let (to, rx) = channel::<ToWorker>();
        let (tx, from) = channel::<FromWorker>();
        let thread = std::thread::spawn(move || {
            let mut worker = match make() {
                Ok(w) => w,
                Err(e) => {
                    let _ = tx.send(FromWorker::Failed(e));
                    return;
                }
            };
            while let Ok(msg) = rx.recv() {
                let reply = match msg {
                    ToWorker::Weights(version, weights) => {
                        match worker.set_weights(version, &weights) {
                            Ok(()) => FromWorker::Chunk(Box::new(worker.collect())),
                            Err(e) => FromWorker::Failed(e),
                        }
                    }
                    ToWorker::Snapshot => FromWorker::Snapshot(Box::new(worker.snapshot())),
                };
                if tx.send(reply).is_err() {
                    return;
                }
            }
        });
        LocalTransport {
            to: Some(to),
            from,
            thread: Some(thread),
            stop,
            stopping: false,
        }
    }

    fn send(&self, msg: ToWorker) -> Result<(), TransportError> {
        self.to
            .as_ref()
            .and_then(|to| to.send(msg).ok())
            .ok_or(TransportError::WorkerStopped)
    }

    fn recv(&self) -> Result<FromWorker, TransportError> {
        match self.from.recv() {
            Ok(FromWorker::Failed(e)) => Err(TransportError::Worker(e)),
            Ok(m) => Ok(m),
            Err(_) => Err(TransportError::WorkerStopped),
        }
    }
}

impl Transport for LocalTransport {
    fn publish(
        &mut self,
        version: PolicyVersion,
        weights: Arc<FlatWeights>,
    ) -> Result<(), TransportError> {
        if self.stop.is_requested() {
            self.stopping = true;
            return Ok(());
        }
        self.send(ToWorker::Weights(version, weights))
    }

    fn next_chunk(&mut self) -> Result<Option<TrajectoryChunk>, TransportError> {
        if self.stopping {
            return Ok(None);
        }
        match self.recv()? {
            FromWorker::Chunk(c) => Ok(Some(*c)),
            _ => Err(TransportError::OutOfTurn {
                expected: "a chunk",
            }),
        }
    }

    fn snapshot(&mut self) -> Result<Option<WorkerSnapshot>, TransportError> {
        self.send(ToWorker::Snapshot)?;
        match self.recv()? {
            FromWorker::Snapshot(s) => Ok(Some(*s)),
            _ => Err(TransportError::OutOfTurn {
                expected: "a snapshot",
            }),
        }
    }
}

impl Drop for LocalTransport {
    fn drop(&mut self) {
        self.to.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Trains in local mode until `config.train.total_steps`; writes the run
/// directory and returns the summary.
pub fn run_local(
    config: &RunConfig,
    opts: &RunOptions,
    out: &mut impl std::io::Write,
) -> Result<Summary, LearnerError> {
    run_local_until(config, opts, &StopRequest::new(), out)
}

/// [`run_local`], ending early with a final `RUN_DIR/last` once `stop` is
/// requested (at the next update boundary: the chunk being collected and
/// the update being made when it comes are finished and kept).
pub fn run_local_until(
    config: &RunConfig,
    opts: &RunOptions,
    stop: &StopRequest,
    out: &mut impl std::io::Write,
) -> Result<Summary, LearnerError> {
    let stop = stop.clone();
    let (policy, ppo, seed) = (config.policy.clone(), config.ppo.clone(), config.train.seed);
    let make = move |start: EngineStart| {
        LocalTransport::spawn(
            move || {
                // One thread: batched inference over 32 environments gains
                // nothing from a second, and a second OpenMP team on this thread
                // would contend with the update's and slow it down
                // (docs/results/distributed/NOTES.md).
                tch::set_num_threads(1);
                let worker = match start.worker {
                    Some(s) => RolloutWorker::restore(start.sim, &policy, s),
                    None => Ok(RolloutWorker::new(
                        start.sim,
                        start.shape.kind,
                        &policy,
                        ppo.num_envs,
                        ppo.n_steps,
                        seed,
                    )),
                };
                // The rollouts alternate with the updates, so the update's
                // second core is idle during them: the critic's steps run
                // there (the same chunks bit for bit).
                worker.map(|w| {
                    if ppo.networks_in_parallel() {
                        w.with_parallel_critic()
                    } else {
                        w
                    }
                })
            },
            stop,
        )
    };
    let hooks = EngineHooks {
        observer: &NoObserver,
        checkpoint_seconds: None,
    };
    let sim = opts.sim(config)?;
    run_engine(config, opts, sim, "local", make, &hooks, out)
}
