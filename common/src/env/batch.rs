//! `EnvBatch`: B environments stepped at once into preallocated buffers, with
//! the tracker and the policy input included. This is what rollout workers
//! run.
//!
//! An environment whose episode ends is reset at once to its next training
//! episode; the observation that ended the episode is kept in `final_obs`
//! (a truncated episode bootstraps from it).

use std::sync::Arc;

use crate::env::act::Action;
use crate::env::dialog::DialogMacro;
use crate::env::input::{InputKind, InputLayout};
use crate::env::seeds::{SlotGroup, slot_episode_seed};
use crate::env::sim::{EnvState, EpisodeStats, Observation, Sim};
use crate::env::tracker::Tracker;

/// Why a batch step was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BatchError {
    /// The action slice does not have one action per environment.
    #[error("expected {expected} actions, one per environment, got {got}")]
    WrongCount {
        /// B.
        expected: usize,
        /// The slice's length.
        got: usize,
    },
    /// An action index is not below A.
    #[error("action {action} of environment {env} is out of range (A = {num_actions})")]
    OutOfRange {
        /// The environment.
        env: usize,
        /// The index given.
        action: u32,
        /// A.
        num_actions: usize,
    },
}

/// A [`BatchSnapshot`] that does not fit the simulator it is restored on.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("batch snapshot does not fit {envs} environments of this domain")]
pub struct SnapshotMismatch {
    /// The snapshot's environments.
    pub envs: usize,
}

/// Everything an [`EnvBatch`] needs to continue exactly where it was,
/// except the simulator (for checkpoints).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BatchSnapshot {
    run_seed: u64,
    group: SlotGroup,
    kind: InputKind,
    states: Vec<EnvState>,
    trackers: Vec<Tracker>,
    prev_actions: Vec<Option<Action>>,
    last_obs: Vec<Observation>,
    episodes_started: Vec<u64>,
    obs: Vec<f32>,
}

/// B environments with their trackers and input buffers.
#[derive(Debug, Clone)]
pub struct EnvBatch {
    sim: Arc<Sim>,
    layout: InputLayout,
    run_seed: u64,
    /// The env slots the batch plays (environment i is slot `group.first + i`).
    group: SlotGroup,
    /// `[B]` hidden states.
    states: Vec<EnvState>,
    /// `[B]` trackers.
    trackers: Vec<Tracker>,
    /// `[B]` the previous action of each episode (`None` at t = 0).
    prev_actions: Vec<Option<Action>>,
    /// `[B]` the latest observation of each episode (what `obs` encodes).
    last_obs: Vec<Observation>,
    /// `[B]` how many episodes each environment has started.
    episodes_started: Vec<u64>,
    /// `[B, dim]` each environment's current policy input.
    obs: Vec<f32>,
    /// `[B, dim]` the input that ended the last episode; valid where `done`.
    final_obs: Vec<f32>,
    /// `[B]` the last step's rewards.
    rewards: Vec<f32>,
    /// `[B]` the last step ended the episode by a report.
    terminated: Vec<bool>,
    /// `[B]` the last step hit `max_steps`.
    truncated: Vec<bool>,
    /// Episodes that ended on the last step: (environment, metrics).
    finished: Vec<(usize, EpisodeStats)>,
    /// Environment steps the last step took (B, or more for DP+P macros).
    env_steps: u64,
}

impl EnvBatch {
    /// `num_envs` environments; environment i plays the training episodes
    /// `train_episode_seed(run_seed, i, k)` for k = 0, 1, … (slots
    /// `0 .. num_envs` in generation 0).
    pub fn new(sim: Arc<Sim>, kind: InputKind, num_envs: usize, run_seed: u64) -> EnvBatch {
        EnvBatch::for_slots(sim, kind, run_seed, SlotGroup::first_run(num_envs))
    }

    /// The env slots of `group`: environment i plays slot `group.first + i`'s
    /// episodes, `slot_episode_seed(run_seed, slot, group.generation, k)`.
    pub fn for_slots(sim: Arc<Sim>, kind: InputKind, run_seed: u64, group: SlotGroup) -> EnvBatch {
        let layout = InputLayout::new(kind, sim.actions(), sim.config().max_steps);
        let e = sim.domain().num_entities();
        let dim = layout.dim;
        let num_envs = group.count;
        let states: Vec<EnvState> = group
            .slots()
            .map(|s| sim.new_state(slot_episode_seed(run_seed, s, group.generation, 0)))
            .collect();
        let mut batch = EnvBatch {
            last_obs: vec![
                Observation {
                    robot_room: sim.domain().entrance,
                    user_present: true,
                    feedback: crate::env::act::Feedback::None,
                    t: 0
                };
                num_envs
            ],
            states,
            trackers: vec![Tracker::new(e); num_envs],
            prev_actions: vec![None; num_envs],
            episodes_started: vec![0; num_envs],
            obs: vec![0.0; num_envs * dim],
            final_obs: vec![0.0; num_envs * dim],
            rewards: vec![0.0; num_envs],
            terminated: vec![false; num_envs],
            truncated: vec![false; num_envs],
            finished: Vec::with_capacity(num_envs),
            env_steps: 0,
            sim,
            layout,
            run_seed,
            group,
        };
        for i in 0..num_envs {
            batch.start_episode(i);
        }
        batch
    }

    fn start_episode(&mut self, i: usize) {
        let seed = slot_episode_seed(
            self.run_seed,
            self.group.first + i,
            self.group.generation,
            self.episodes_started[i],
        );
        self.episodes_started[i] += 1;
        let obs = self.sim.reset(&mut self.states[i], seed);
        self.trackers[i].reset();
        self.prev_actions[i] = None;
        self.last_obs[i] = obs;
        let dim = self.layout.dim;
        self.layout.encode(
            &obs,
            &self.trackers[i],
            None,
            &mut self.obs[i * dim..(i + 1) * dim],
        );
    }

    /// Ends every environment's episode where it is and starts the next
    /// one of its stream (Gymnasium's `reset()` without a seed).
    pub fn start_next_episodes(&mut self) {
        for i in 0..self.states.len() {
            self.start_episode(i);
        }
    }

    /// Steps every environment with its action index; finished episodes are
    /// recorded in `finished` and reset. Refuses the whole step, changing
    /// nothing, if any action is out of range.
    pub fn step(&mut self, actions: &[u32]) -> Result<(), BatchError> {
        let b = self.states.len();
        if actions.len() != b {
            return Err(BatchError::WrongCount {
                expected: b,
                got: actions.len(),
            });
        }
        let space = self.sim.actions();
        if let Some((env, &action)) = actions
            .iter()
            .enumerate()
            .find(|(_, a)| **a as usize >= space.len())
        {
            return Err(BatchError::OutOfRange {
                env,
                action,
                num_actions: space.len(),
            });
        }
        self.finished.clear();
        for (i, &index) in actions.iter().enumerate() {
            let action = space.decode(index as usize).expect("checked above");
            let step = self.step_one(i, action);
            self.rewards[i] = step.reward;
            self.terminated[i] = step.terminated;
            self.truncated[i] = step.truncated;
        }
        self.env_steps = actions.len() as u64;
        Ok(())
    }

    /// DP+P's step: each environment takes one dialog decision (`inform e`
    /// for e < E, `report` for E). An inform about another room than the
    /// robot's runs the planner first (ENV_SPEC §7); the decision's reward
    /// is the sum over its environment steps, and the macro stops where the
    /// episode ends. Refuses the whole step if any decision is out of range.
    pub fn step_dialog(&mut self, decisions: &[u32]) -> Result<(), BatchError> {
        let b = self.states.len();
        if decisions.len() != b {
            return Err(BatchError::WrongCount {
                expected: b,
                got: decisions.len(),
            });
        }
        let e = self.sim.domain().num_entities();
        if let Some((env, &action)) = decisions.iter().enumerate().find(|(_, d)| **d as usize > e) {
            return Err(BatchError::OutOfRange {
                env,
                action,
                num_actions: e + 1,
            });
        }
        self.finished.clear();
        self.env_steps = 0;
        for (i, &d) in decisions.iter().enumerate() {
            let plan = DialogMacro::new(self.sim.domain(), d as usize).expect("checked above");
            let robot = self.states[i].robot_room();
            let (reward, last, steps) = plan.carry_out(robot, |action| {
                let step = self.step_one(i, action);
                (step, self.states[i].robot_room())
            });
            self.env_steps += steps;
            self.rewards[i] = reward;
            self.terminated[i] = last.terminated;
            self.truncated[i] = last.truncated;
        }
        Ok(())
    }

    /// One environment step of environment i: simulator, tracker, input;
    /// an episode that ends is recorded in `finished` and reset.
    fn step_one(&mut self, i: usize, action: Action) -> crate::env::sim::Step {
        let dim = self.layout.dim;
        let step = self.sim.step(&mut self.states[i], action);
        self.trackers[i].update(action, step.observation.feedback);
        let before_action = self.prev_actions[i].replace(action);
        let before = std::mem::replace(&mut self.last_obs[i], step.observation);
        let row = i * dim..(i + 1) * dim;
        if step.done() {
            self.layout.encode(
                &step.observation,
                &self.trackers[i],
                Some(action),
                &mut self.final_obs[row],
            );
            self.finished.push((i, self.states[i].stats()));
            self.start_episode(i);
        } else {
            self.layout.update(
                &before,
                before_action,
                action,
                &step.observation,
                &self.trackers[i],
                &mut self.obs[row],
            );
        }
        step
    }

    /// Environment steps the last `step` or `step_dialog` took, over all
    /// environments.
    pub fn last_env_steps(&self) -> u64 {
        self.env_steps
    }

    /// The state to continue from later.
    pub fn snapshot(&self) -> BatchSnapshot {
        BatchSnapshot {
            run_seed: self.run_seed,
            group: self.group,
            kind: self.layout.kind,
            states: self.states.clone(),
            trackers: self.trackers.clone(),
            prev_actions: self.prev_actions.clone(),
            last_obs: self.last_obs.clone(),
            episodes_started: self.episodes_started.clone(),
            obs: self.obs.clone(),
        }
    }

    /// A batch that continues from `snapshot` on `sim`; refuses a snapshot
    /// whose shapes do not fit the simulator.
    pub fn restore(sim: Arc<Sim>, snapshot: BatchSnapshot) -> Result<EnvBatch, SnapshotMismatch> {
        let layout = InputLayout::new(snapshot.kind, sim.actions(), sim.config().max_steps);
        let b = snapshot.states.len();
        let e = sim.domain().num_entities();
        if snapshot.group.count != b
            || snapshot.obs.len() != b * layout.dim
            || snapshot.trackers.len() != b
            || snapshot.trackers.iter().any(|t| t.states().len() != e)
            || [
                snapshot.prev_actions.len(),
                snapshot.last_obs.len(),
                snapshot.episodes_started.len(),
            ] != [b; 3]
        {
            return Err(SnapshotMismatch { envs: b });
        }
        Ok(EnvBatch {
            final_obs: vec![0.0; b * layout.dim],
            rewards: vec![0.0; b],
            terminated: vec![false; b],
            truncated: vec![false; b],
            finished: Vec::with_capacity(b),
            env_steps: 0,
            states: snapshot.states,
            trackers: snapshot.trackers,
            prev_actions: snapshot.prev_actions,
            last_obs: snapshot.last_obs,
            episodes_started: snapshot.episodes_started,
            obs: snapshot.obs,
            sim,
            layout,
            run_seed: snapshot.run_seed,
            group: snapshot.group,
        })
    }

    /// The env slots the batch plays.
    pub fn group(&self) -> SlotGroup {
        self.group
    }

    /// The run seed the slots' streams derive from.
    pub fn run_seed(&self) -> u64 {
        self.run_seed
    }

    /// B.
    pub fn num_envs(&self) -> usize {
        self.states.len()
    }

    /// The input layout.
    pub fn layout(&self) -> &InputLayout {
        &self.layout
    }

    /// The simulator.
    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    /// `[B, dim]` current inputs, row-major.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// `[B, dim]` final inputs of the episodes that just ended (rows where
    /// `terminated` or `truncated`).
    pub fn final_obs(&self) -> &[f32] {
        &self.final_obs
    }

    /// `[B]` last rewards.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// `[B]` last step ended by a report.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// `[B]` last step hit `max_steps`.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// Episodes that ended on the last step.
    pub fn finished(&self) -> &[(usize, EpisodeStats)] {
        &self.finished
    }

    /// The hidden state of environment i (for tests and transcripts).
    pub fn state(&self, i: usize) -> &EnvState {
        &self.states[i]
    }

    /// The tracker of environment i.
    pub fn tracker(&self, i: usize) -> &Tracker {
        &self.trackers[i]
    }
}
