//! Rollout workers: a batch of environments driven by a copy of the policy,
//! producing trajectory chunks — `n_steps` per environment with the chunk's
//! initial recurrent state, behaviour log-probabilities, values, rewards,
//! episode starts, terminations, truncations and the policy version that
//! produced them. This is the engine's unit of exchange: local mode moves
//! chunks through in-process channels, the distributed mode over gRPC.
//!
//! Timeline of one environment: at step t the policy reads `obs[t]` with the
//! recurrent state `h[t−1]` (zeroed first where `episode_starts[t]`), acts,
//! and the environment answers; a chunk's `initial_state` is the state before
//! its step 0.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::agent::policy::{
    ActorCritic, CriticNetwork, FlatWeights, PolicyConfig, RecurrentState, WeightsError,
};
use crate::agent::sequence::SequenceMethod;
use crate::env::batch::{EnvBatch, SnapshotMismatch};
use crate::env::input::{InputKind, RunShape};
use crate::env::seeds::{SlotGroup, slot_sampling_seed};
use crate::env::sim::{EpisodeStats, Sim};

/// Why a rollout worker refused weights or a snapshot.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RolloutError {
    /// The weights do not fit the worker's model.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// The snapshot's environments do not fit the simulator.
    #[error(transparent)]
    BatchSnapshot(#[from] SnapshotMismatch),
    /// The snapshot's recurrent state does not fit the model.
    #[error("worker snapshot's recurrent state does not fit the model")]
    StateSnapshot,
}

/// A policy version: how many updates produced the weights.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
#[serde(transparent)]
pub struct PolicyVersion(pub u64);

impl PolicyVersion {
    /// The version after one more update.
    pub fn next(self) -> PolicyVersion {
        PolicyVersion(self.0 + 1)
    }
}

/// A slot group an actor holds (sync mode), from the first policy version
/// it collects it for: a group whose slots already delivered the current
/// version's chunk (its former holder's) starts at the next version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct HeldGroup {
    /// The slots.
    pub group: SlotGroup,
    /// The first version to collect it for.
    pub from: PolicyVersion,
}

/// Which chunks an update may use, by how many versions older than the
/// learner's policy they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum StalenessPolicy {
    /// Only chunks of the current version (reproducible with fixed seeds).
    Sync,
    /// Chunks at most `max_policy_lag` versions old; the PPO ratio is taken
    /// against their behaviour log-probabilities.
    Async {
        /// Most versions a chunk may lag.
        max_policy_lag: u32,
    },
}

impl StalenessPolicy {
    /// Whether a chunk of `chunk` may train the policy at `current`.
    pub fn accepts(self, chunk: PolicyVersion, current: PolicyVersion) -> bool {
        match self {
            StalenessPolicy::Sync => chunk == current,
            StalenessPolicy::Async { max_policy_lag } => {
                chunk <= current && current.0 - chunk.0 <= u64::from(max_policy_lag)
            }
        }
    }
}

/// `n_steps` steps of `num_envs` environments, time-major (`[T, B, …]`,
/// index `t * B + b`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryChunk {
    /// The weights that acted.
    pub policy_version: PolicyVersion,
    /// B.
    pub num_envs: usize,
    /// T.
    pub n_steps: usize,
    /// Width of one observation.
    pub obs_dim: usize,
    /// `[T, B, obs_dim]` policy inputs.
    pub obs: Vec<f32>,
    /// `[T, B]` an episode starts at this step (the state is zeroed before it).
    pub episode_starts: Vec<bool>,
    /// `[T, B]` action indices.
    pub actions: Vec<u32>,
    /// `[T, B]` behaviour log-probabilities of the actions.
    pub log_probs: Vec<f32>,
    /// `[T, B]` the critic's values.
    pub values: Vec<f32>,
    /// `[T, B]` rewards.
    pub rewards: Vec<f32>,
    /// `[T, B]` the episode ended by a report.
    pub terminated: Vec<bool>,
    /// `[T, B]` the episode hit `max_steps`.
    pub truncated: Vec<bool>,
    /// `[T, B]` the critic's value of the last observation where truncated, else 0.
    pub truncation_values: Vec<f32>,
    /// `[B]` the critic's value of the observation after the chunk.
    pub last_values: Vec<f32>,
    /// Environment steps the chunk took: `T × B` for the joint policy,
    /// more for DP+P, whose decisions may run the planner first.
    pub env_steps: u64,
    /// The recurrent state before step 0: actor h, actor c, critic h, critic c,
    /// each `[B, H]`.
    pub initial_state: [Vec<f32>; 4],
    /// Episodes that ended within the chunk.
    pub episodes: Vec<EpisodeStats>,
}

impl TrajectoryChunk {
    /// An empty chunk with room for `n_steps × num_envs` steps: every
    /// per-step array `[T, B]` (`obs` `[T, B, obs_dim]`), `last_values` `[B]`.
    pub fn with_capacity(
        policy_version: PolicyVersion,
        num_envs: usize,
        n_steps: usize,
        obs_dim: usize,
    ) -> TrajectoryChunk {
        let n = n_steps * num_envs;
        TrajectoryChunk {
            policy_version,
            num_envs,
            n_steps,
            obs_dim,
            obs: Vec::with_capacity(n * obs_dim),
            episode_starts: Vec::with_capacity(n),
            actions: Vec::with_capacity(n),
            log_probs: Vec::with_capacity(n),
            values: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            terminated: Vec::with_capacity(n),
            truncated: Vec::with_capacity(n),
            truncation_values: Vec::with_capacity(n),
            last_values: Vec::with_capacity(num_envs),
            env_steps: 0,
            initial_state: Default::default(),
            episodes: Vec::new(),
        }
    }

    /// Chunks of the same `n_steps` and `obs_dim` side by side along the
    /// environment axis: each environment's sequence keeps its own initial
    /// state and bootstrap value, so one update can train on chunks from
    /// several workers. The result carries the oldest policy version.
    ///
    /// Panics on an empty list or mismatched `n_steps` / `obs_dim` (callers
    /// validate chunks first).
    pub fn concat_envs(chunks: Vec<TrajectoryChunk>) -> TrajectoryChunk {
        assert!(!chunks.is_empty(), "concat_envs of no chunks");
        if chunks.len() == 1 {
            return chunks.into_iter().next().expect("one chunk");
        }
        let (t_len, dim) = (chunks[0].n_steps, chunks[0].obs_dim);
        assert!(
            chunks
                .iter()
                .all(|c| c.n_steps == t_len && c.obs_dim == dim),
            "concat_envs: chunks differ in n_steps or obs_dim"
        );
        let b: usize = chunks.iter().map(|c| c.num_envs).sum();
        let version = chunks
            .iter()
            .map(|c| c.policy_version)
            .min()
            .expect("chunks");
        let mut out = TrajectoryChunk::with_capacity(version, b, t_len, dim);
        out.env_steps = chunks.iter().map(|c| c.env_steps).sum();
        for t in 0..t_len {
            for c in &chunks {
                let rows = t * c.num_envs..(t + 1) * c.num_envs;
                out.obs
                    .extend_from_slice(&c.obs[rows.start * dim..rows.end * dim]);
                out.episode_starts
                    .extend_from_slice(&c.episode_starts[rows.clone()]);
                out.actions.extend_from_slice(&c.actions[rows.clone()]);
                out.log_probs.extend_from_slice(&c.log_probs[rows.clone()]);
                out.values.extend_from_slice(&c.values[rows.clone()]);
                out.rewards.extend_from_slice(&c.rewards[rows.clone()]);
                out.terminated
                    .extend_from_slice(&c.terminated[rows.clone()]);
                out.truncated.extend_from_slice(&c.truncated[rows.clone()]);
                out.truncation_values
                    .extend_from_slice(&c.truncation_values[rows]);
            }
        }
        for c in chunks {
            out.last_values.extend_from_slice(&c.last_values);
            for (dst, src) in out.initial_state.iter_mut().zip(&c.initial_state) {
                dst.extend_from_slice(src);
            }
            out.episodes.extend(c.episodes);
        }
        out
    }

    /// `[T, B]`: the episode ended on this step, either way.
    pub fn episode_ends(&self) -> Vec<bool> {
        self.terminated
            .iter()
            .zip(&self.truncated)
            .map(|(a, b)| *a || *b)
            .collect()
    }
}

/// Samples an index from probabilities (inverse CDF); the last index
/// absorbs rounding.
pub fn sample_categorical(probs: &[f32], u: f32) -> usize {
    let mut acc = 0.0f32;
    for (i, p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i;
        }
    }
    probs.len() - 1
}

/// Everything a [`RolloutWorker`] needs to continue exactly, except the
/// simulator and the weights (for checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerSnapshot {
    batch: crate::env::batch::BatchSnapshot,
    state: [Vec<f32>; 4],
    starts: Vec<bool>,
    rngs: Vec<Xoshiro256PlusPlus>,
    n_steps: usize,
}

/// A batch of environments and the policy that drives them.
#[derive(Debug)]
pub struct RolloutWorker {
    batch: EnvBatch,
    model: ActorCritic,
    version: PolicyVersion,
    state: RecurrentState,
    /// `[B]` the current observation starts an episode.
    starts: Vec<bool>,
    /// `[B]` each environment's action sampling (its slot's stream).
    rngs: Vec<Xoshiro256PlusPlus>,
    n_steps: usize,
    /// With [`RolloutWorker::with_parallel_critic`]: the thread the
    /// critic's step runs on while the actor's runs on this one.
    critic: Option<CriticThread>,
}

/// One critic step's input: observations `[B, in]`, episode starts and the
/// critic's state.
type CriticStep = (Tensor, Vec<bool>, tch::nn::LSTMState);

/// A thread of its own (one torch thread) that owns a handle on the
/// critic's variables and runs its steps: the values `[B]` and the next
/// critic state. The handle shares the model's variables, so new weights
/// loaded between chunks reach it.
#[derive(Debug)]
struct CriticThread {
    to: Option<Sender<CriticStep>>,
    from: Receiver<(Tensor, tch::nn::LSTMState)>,
    thread: Option<JoinHandle<()>>,
}

impl CriticThread {
    fn spawn(critic: CriticNetwork) -> CriticThread {
        let (to, requests) = channel::<CriticStep>();
        let (replies, from) = channel();
        let thread = std::thread::Builder::new()
            .name("rollout-critic".into())
            .spawn(move || {
                tch::set_num_threads(1);
                while let Ok((obs, starts, state)) = requests.recv() {
                    let (values, next) = tch::no_grad(|| {
                        critic.values(&obs.unsqueeze(0), &starts, &state, SequenceMethod::StepLoop)
                    });
                    let next = next.expect("the step loop gives the final state");
                    if replies.send((values.squeeze_dim(0), next)).is_err() {
                        return;
                    }
                }
            })
            .expect("spawn the rollout's critic thread");
        CriticThread {
            to: Some(to),
            from,
            thread: Some(thread),
        }
    }

    /// Starts a step; [`CriticThread::finish`] takes its result.
    fn start(&self, obs: &Tensor, starts: &[bool], state: &tch::nn::LSTMState) {
        let state = tch::nn::LSTMState((state.0.0.shallow_clone(), state.0.1.shallow_clone()));
        self.to
            .as_ref()
            .expect("open until dropped")
            .send((obs.shallow_clone(), starts.to_vec(), state))
            .expect("the critic thread runs while the worker does");
    }

    fn finish(&self) -> (Tensor, tch::nn::LSTMState) {
        self.from
            .recv()
            .expect("the critic thread answers every step")
    }
}

impl Drop for CriticThread {
    fn drop(&mut self) {
        self.to.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl RolloutWorker {
    /// `num_envs` environments of `sim` seeded by `seed` (env slots
    /// `0 .. num_envs` in generation 0), a model of `config` (weights arrive
    /// with [`RolloutWorker::set_weights`]).
    pub fn new(
        sim: Arc<Sim>,
        kind: InputKind,
        config: &PolicyConfig,
        num_envs: usize,
        n_steps: usize,
        seed: u64,
    ) -> RolloutWorker {
        RolloutWorker::for_slots(
            sim,
            kind,
            config,
            SlotGroup::first_run(num_envs),
            n_steps,
            seed,
        )
    }

    /// The env slots of `group` in a run seeded `run_seed`: each
    /// environment plays its slot's episodes and samples from its slot's
    /// stream, so the chunk does not depend on who collects it.
    pub fn for_slots(
        sim: Arc<Sim>,
        kind: InputKind,
        config: &PolicyConfig,
        group: SlotGroup,
        n_steps: usize,
        run_seed: u64,
    ) -> RolloutWorker {
        let batch = EnvBatch::for_slots(sim, kind, run_seed, group);
        let num_envs = group.count;
        let model = ActorCritic::new(
            config,
            batch.layout().dim,
            RunShape::new(batch.layout().kind, batch.sim()).num_actions,
            Device::Cpu,
        );
        let state = model.zero_state(num_envs);
        RolloutWorker {
            batch,
            state,
            model,
            version: PolicyVersion(0),
            starts: vec![true; num_envs],
            rngs: group
                .slots()
                .map(|s| {
                    Xoshiro256PlusPlus::seed_from_u64(slot_sampling_seed(
                        run_seed,
                        s,
                        group.generation,
                    ))
                })
                .collect(),
            n_steps,
            critic: None,
        }
    }

    /// Runs the critic's step of every batch step on a second thread while
    /// the actor's runs on this one (separate networks; a shared body has
    /// no critic of its own and steps as before): for local mode, whose
    /// rollouts alternate with the updates, so a second core is idle during
    /// them. The same logits, values and states bit for bit.
    pub fn with_parallel_critic(mut self) -> RolloutWorker {
        if let Some((_, critic)) = self.model.networks() {
            self.critic = Some(CriticThread::spawn(critic));
        }
        self
    }

    /// Swaps in a new policy version (between chunks, never mid-chunk).
    pub fn set_weights(
        &mut self,
        version: PolicyVersion,
        weights: &FlatWeights,
    ) -> Result<(), RolloutError> {
        self.model.load_flat(weights)?;
        self.version = version;
        Ok(())
    }

    /// The state to continue from later (between chunks).
    pub fn snapshot(&self) -> WorkerSnapshot {
        WorkerSnapshot {
            batch: self.batch.snapshot(),
            state: self.state.to_vecs(),
            starts: self.starts.clone(),
            rngs: self.rngs.clone(),
            n_steps: self.n_steps,
        }
    }

    /// A worker that continues from `snapshot`, with a model of `config`
    /// (weights arrive with [`RolloutWorker::set_weights`]).
    pub fn restore(
        sim: Arc<Sim>,
        config: &PolicyConfig,
        snapshot: WorkerSnapshot,
    ) -> Result<RolloutWorker, RolloutError> {
        let batch = EnvBatch::restore(sim, snapshot.batch)?;
        let b = batch.num_envs();
        let model = ActorCritic::new(
            config,
            batch.layout().dim,
            RunShape::new(batch.layout().kind, batch.sim()).num_actions,
            Device::Cpu,
        );
        let hidden = config.hidden;
        if snapshot
            .state
            .iter()
            .any(|v| v.len() as i64 != b as i64 * hidden)
            || snapshot.starts.len() != b
            || snapshot.rngs.len() != b
        {
            return Err(RolloutError::StateSnapshot);
        }
        Ok(RolloutWorker {
            state: RecurrentState::from_vecs(&snapshot.state, b as i64, hidden),
            batch,
            model,
            version: PolicyVersion(0),
            starts: snapshot.starts,
            rngs: snapshot.rngs,
            n_steps: snapshot.n_steps,
            critic: None,
        })
    }

    /// The env slots the worker plays.
    pub fn group(&self) -> SlotGroup {
        self.batch.group()
    }

    /// Runs `n_steps` batch steps and returns them as a chunk.
    pub fn collect(&mut self) -> TrajectoryChunk {
        let (b, t_len, dim) = (self.batch.num_envs(), self.n_steps, self.batch.layout().dim);
        let mut chunk = TrajectoryChunk::with_capacity(self.version, b, t_len, dim);
        // Written by environment index as episodes are cut, not pushed.
        chunk.truncation_values = vec![0.0; b * t_len];
        chunk.initial_state = self.state.to_vecs();
        let mut actions = vec![0u32; b];
        for t in 0..t_len {
            let obs = Tensor::from_slice(self.batch.obs()).view([b as i64, dim as i64]);
            let starts = bools(&self.starts);
            let (logits, values, next) = match &self.critic {
                Some(critic) => {
                    critic.start(&obs, &self.starts, &self.state.critic);
                    let (logits, acted) = self.model.act_step(&obs, &starts, &self.state);
                    let (values, next_critic) = critic.finish();
                    let next = RecurrentState {
                        actor: acted.actor,
                        critic: next_critic,
                    };
                    (logits, values, next)
                }
                None => self.model.step(&obs, &starts, &self.state),
            };
            let log_p = logits.log_softmax(-1, Kind::Float);
            let log_p: Vec<f32> = Vec::try_from(log_p.flatten(0, -1)).expect("f32 logits");
            let values: Vec<f32> = Vec::try_from(values).expect("f32 values");
            let a_len = log_p.len() / b;
            let mut probs = vec![0.0f32; a_len];
            for (i, (action, rng)) in actions.iter_mut().zip(&mut self.rngs).enumerate() {
                let row = &log_p[i * a_len..(i + 1) * a_len];
                for (p, lp) in probs.iter_mut().zip(row) {
                    *p = lp.exp();
                }
                let a = sample_categorical(&probs, rng.random::<f32>());
                *action = a as u32;
                chunk.log_probs.push(row[a]);
            }
            chunk.obs.extend_from_slice(self.batch.obs());
            chunk.episode_starts.extend_from_slice(&self.starts);
            chunk.actions.extend_from_slice(&actions);
            chunk.values.extend_from_slice(&values);
            match self.batch.layout().kind {
                InputKind::Joint => self.batch.step(&actions),
                InputKind::DpP => self.batch.step_dialog(&actions),
            }
            .expect("sampled actions are below the policy's action count");
            chunk.env_steps += self.batch.last_env_steps();
            self.state = next;
            chunk.rewards.extend_from_slice(self.batch.rewards());
            chunk.terminated.extend_from_slice(self.batch.terminated());
            chunk.truncated.extend_from_slice(self.batch.truncated());
            chunk
                .episodes
                .extend(self.batch.finished().iter().map(|(_, s)| *s));
            if self.batch.truncated().iter().any(|x| *x) {
                let final_obs =
                    Tensor::from_slice(self.batch.final_obs()).view([b as i64, dim as i64]);
                let no_starts = Tensor::zeros([b as i64], (Kind::Float, Device::Cpu));
                let v: Vec<f32> =
                    Vec::try_from(self.model.values(&final_obs, &no_starts, &self.state))
                        .expect("f32");
                for (i, truncated) in self.batch.truncated().iter().enumerate() {
                    if *truncated {
                        chunk.truncation_values[t * b + i] = v[i];
                    }
                }
            }
            for (s, (term, trunc)) in self
                .starts
                .iter_mut()
                .zip(self.batch.terminated().iter().zip(self.batch.truncated()))
            {
                *s = *term || *trunc;
            }
        }
        let obs = Tensor::from_slice(self.batch.obs()).view([b as i64, dim as i64]);
        chunk.last_values =
            Vec::try_from(self.model.values(&obs, &bools(&self.starts), &self.state)).expect("f32");
        chunk
    }
}

fn bools(xs: &[bool]) -> Tensor {
    let v: Vec<f32> = xs.iter().map(|&x| f32::from(u8::from(x))).collect();
    Tensor::from_slice(&v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn staleness_policies_accept_by_lag() {
        let v = PolicyVersion;
        assert!(StalenessPolicy::Sync.accepts(v(4), v(4)));
        assert!(!StalenessPolicy::Sync.accepts(v(3), v(4)));
        let lag2 = StalenessPolicy::Async { max_policy_lag: 2 };
        assert!(lag2.accepts(v(2), v(4)));
        assert!(!lag2.accepts(v(1), v(4)));
        assert!(
            !lag2.accepts(v(5), v(4)),
            "a future version is never accepted"
        );
    }

    /// The critic on its own thread changes nothing: the same chunks, bit
    /// for bit, over several chunks and a change of weights.
    #[test]
    fn a_parallel_critic_collects_the_same_chunks() {
        let sim = Arc::new(Sim::paper());
        let config = PolicyConfig {
            hidden: 16,
            mlp_hidden: 8,
            ..PolicyConfig::default()
        };
        let first = ActorCritic::new_seeded(&config, 79, 20, Device::Cpu, 3).to_flat();
        let second = ActorCritic::new_seeded(&config, 79, 20, Device::Cpu, 4).to_flat();
        let chunks = |parallel: bool| {
            let mut w = RolloutWorker::new(sim.clone(), InputKind::Joint, &config, 4, 40, 9);
            if parallel {
                w = w.with_parallel_critic();
                assert!(w.critic.is_some());
            }
            let mut out = Vec::new();
            for weights in [&first, &first, &second] {
                w.set_weights(PolicyVersion(1), weights).unwrap();
                out.push(w.collect());
            }
            out
        };
        let (one, two) = (chunks(false), chunks(true));
        assert!(
            one[0].episode_starts[4..].iter().any(|&s| s),
            "episodes end inside a chunk"
        );
        assert_eq!(one, two);
    }

    #[test]
    fn concatenated_chunks_keep_every_environment_sequence() {
        let sim = Arc::new(Sim::paper());
        let config = PolicyConfig {
            hidden: 8,
            mlp_hidden: 8,
            ..PolicyConfig::default()
        };
        let weights = ActorCritic::new_seeded(&config, 79, 20, Device::Cpu, 3).to_flat();
        let collect = |envs: usize, seed: u64, v: u64| {
            let mut w = RolloutWorker::new(sim.clone(), InputKind::Joint, &config, envs, 7, seed);
            w.set_weights(PolicyVersion(v), &weights).unwrap();
            let _ = w.collect();
            w.collect()
        };
        let (a, b) = (collect(2, 1, 5), collect(3, 2, 4));
        let c = TrajectoryChunk::concat_envs(vec![a.clone(), b.clone()]);
        assert_eq!((c.num_envs, c.n_steps), (5, 7));
        assert_eq!(c.policy_version, PolicyVersion(4), "the oldest version");
        assert_eq!(c.env_steps, a.env_steps + b.env_steps);
        for t in 0..7 {
            for e in 0..5 {
                let (src, se) = if e < 2 { (&a, e) } else { (&b, e - 2) };
                let (i, j) = (t * 5 + e, t * src.num_envs + se);
                assert_eq!(c.actions[i], src.actions[j]);
                assert_eq!(c.rewards[i], src.rewards[j]);
                assert_eq!(c.episode_starts[i], src.episode_starts[j]);
                assert_eq!(c.log_probs[i], src.log_probs[j]);
                assert_eq!(c.values[i], src.values[j]);
                assert_eq!(c.terminated[i], src.terminated[j]);
                assert_eq!(c.truncated[i], src.truncated[j]);
                assert_eq!(c.truncation_values[i], src.truncation_values[j]);
                assert_eq!(c.obs[i * 79..(i + 1) * 79], src.obs[j * 79..(j + 1) * 79]);
            }
        }
        assert_eq!(c.last_values[..2], a.last_values[..]);
        assert_eq!(c.last_values[2..], b.last_values[..]);
        for k in 0..4 {
            assert_eq!(
                c.initial_state[k][..2 * 8],
                a.initial_state[k][..],
                "state {k}"
            );
            assert_eq!(
                c.initial_state[k][2 * 8..],
                b.initial_state[k][..],
                "state {k}"
            );
        }
        assert_eq!(c.episodes.len(), a.episodes.len() + b.episodes.len());
        assert_eq!(TrajectoryChunk::concat_envs(vec![a.clone()]), a);
    }

    /// A slot simulates the same episodes whichever batch holds it, and
    /// the same chunk whichever worker collects its group; another
    /// generation is another stream.
    #[test]
    fn a_slot_group_plays_its_own_streams_whoever_collects_it() {
        let sim = Arc::new(Sim::paper());
        let group = |first, count, generation| SlotGroup {
            first,
            count,
            generation,
        };
        let mut all = EnvBatch::new(sim.clone(), InputKind::Joint, 8, 5);
        let mut part = EnvBatch::for_slots(sim.clone(), InputKind::Joint, 5, group(4, 4, 0));
        let dim = all.layout().dim;
        for t in 0..120u32 {
            let actions: Vec<u32> = (0..8).map(|i| (t * 7 + i * 3) % 20).collect();
            all.step(&actions).unwrap();
            part.step(&actions[4..]).unwrap();
            assert_eq!(all.obs()[4 * dim..], part.obs()[..], "step {t}");
            assert_eq!(all.rewards()[4..], part.rewards()[..], "step {t}");
            assert_eq!(all.terminated()[4..], part.terminated()[..]);
        }
        let config = PolicyConfig {
            hidden: 8,
            mlp_hidden: 8,
            ..PolicyConfig::default()
        };
        let weights = ActorCritic::new_seeded(&config, 79, 20, Device::Cpu, 3).to_flat();
        let chunk = |g: SlotGroup| {
            let mut w = RolloutWorker::for_slots(sim.clone(), InputKind::Joint, &config, g, 30, 5);
            assert_eq!(w.group(), g);
            w.set_weights(PolicyVersion(1), &weights).unwrap();
            (w.collect(), w.collect())
        };
        assert_eq!(chunk(group(4, 4, 0)), chunk(group(4, 4, 0)));
        let (a, _) = chunk(group(4, 4, 0));
        let (b, _) = chunk(group(4, 4, 1));
        assert_ne!(a.obs, b.obs, "generation 1 plays other episodes");
        let (c, _) = chunk(group(0, 4, 0));
        assert_ne!(a.actions, c.actions, "other slots, other streams");
    }

    #[test]
    fn categorical_sampling_by_inverse_cdf() {
        let p = [0.25f32, 0.5, 0.25];
        assert_eq!(sample_categorical(&p, 0.0), 0);
        assert_eq!(sample_categorical(&p, 0.3), 1);
        assert_eq!(sample_categorical(&p, 0.76), 2);
        assert_eq!(sample_categorical(&p, 0.999_999_9), 2);
    }

    #[test]
    fn chunks_have_their_shapes_and_are_reproducible() {
        let sim = Arc::new(Sim::paper());
        let config = PolicyConfig {
            hidden: 16,
            mlp_hidden: 8,
            ..PolicyConfig::default()
        };
        let weights = ActorCritic::new_seeded(&config, 79, 20, Device::Cpu, 3).to_flat();
        let run = || {
            let mut w = RolloutWorker::new(sim.clone(), InputKind::Joint, &config, 4, 60, 11);
            w.set_weights(PolicyVersion(2), &weights).unwrap();
            (w.collect(), w.collect())
        };
        let (a1, a2) = run();
        let (b1, b2) = run();
        assert_eq!(a1, b1);
        assert_eq!(a2, b2);
        // A worker restored from a snapshot continues exactly.
        let mut w = RolloutWorker::new(sim.clone(), InputKind::Joint, &config, 4, 60, 11);
        w.set_weights(PolicyVersion(2), &weights).unwrap();
        let _ = w.collect();
        let snap = w.snapshot();
        let mut r = RolloutWorker::restore(sim.clone(), &config, snap).unwrap();
        r.set_weights(PolicyVersion(2), &weights).unwrap();
        assert_eq!(r.collect(), a2);
        assert_eq!(a1.obs.len(), 60 * 4 * 79);
        assert_eq!(a1.actions.len(), 240);
        assert_eq!(a1.policy_version, PolicyVersion(2));
        assert!(
            a1.episode_starts[..4].iter().all(|s| *s),
            "every env starts an episode at step 0"
        );
        assert!(a1.initial_state[0].iter().all(|x| *x == 0.0));
        assert!(
            a2.initial_state[0].iter().any(|x| *x != 0.0),
            "the state carries across chunks"
        );
        // 60 steps of 4 envs with max_steps 50: every env ended an episode.
        assert!(a1.episodes.len() >= 4);
        // A step after an episode end is an episode start.
        for t in 1..60 {
            for e in 0..4 {
                let ended = a1.terminated[(t - 1) * 4 + e] || a1.truncated[(t - 1) * 4 + e];
                assert_eq!(a1.episode_starts[t * 4 + e], ended);
            }
        }
        for (i, tr) in a1.truncated.iter().enumerate() {
            if !tr {
                assert_eq!(a1.truncation_values[i], 0.0);
            }
        }
    }
}

#[cfg(test)]
mod dpp_tests {
    use super::*;

    #[test]
    fn dpp_chunks_count_macro_steps() {
        let sim = Arc::new(Sim::paper());
        let config = PolicyConfig {
            hidden: 16,
            mlp_hidden: 8,
            ..PolicyConfig::default()
        };
        let weights = ActorCritic::new_seeded(&config, 75, 13, Device::Cpu, 3).to_flat();
        let mut w = RolloutWorker::new(sim, InputKind::DpP, &config, 4, 30, 5);
        w.set_weights(PolicyVersion(0), &weights).unwrap();
        let c = w.collect();
        assert_eq!(c.obs_dim, 75);
        assert!(c.actions.iter().all(|a| *a <= 12));
        // Informs about other rooms run the planner: more env steps than decisions.
        assert!(c.env_steps > 120, "{}", c.env_steps);
    }
}
