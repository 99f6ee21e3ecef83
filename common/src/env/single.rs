//! `SingleEnv`: one environment that its caller resets and steps, one
//! episode at a time, with the tracker and the policy input — what a
//! Gymnasium `Env` needs (the Python package, `common/python/`).
//!
//! Its episodes are those of environment 0 of an [`EnvBatch`] with the
//! same run seed: the `k`-th episode after a reseed to `run_seed` is
//! `slot_episode_seed(run_seed, 0, 0, k)`. Unlike the batch it does not
//! reset by itself: a step after the episode ended is refused. It keeps
//! every environment step of the last step as a [`StepRecord`] (a DP+P
//! decision can take several), for `render()` and `info`.
//!
//! [`EnvBatch`]: crate::env::batch::EnvBatch

use std::sync::Arc;

use crate::env::act::Action;
use crate::env::dialog::DialogMacro;
use crate::env::eval::{StepRecord, step_recorded};
use crate::env::input::{InputKind, InputLayout, RunShape};
use crate::env::seeds::slot_episode_seed;
use crate::env::sim::{EnvState, EpisodeStats, Observation, Sim};
use crate::env::tracker::Tracker;

/// Why a step was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SingleEnvError {
    /// The episode is over: reset first.
    #[error("the episode is over (it was {how}); reset before stepping again")]
    Finished {
        /// `terminated` or `truncated`.
        how: &'static str,
    },
    /// The action index is not below the method's action count.
    #[error("action {action} is out of range: the policy chooses among {num_actions} actions")]
    OutOfRange {
        /// The index given.
        action: u64,
        /// The method's action count.
        num_actions: usize,
    },
}

/// The outcome of one step (a DP+P decision's summed over its
/// environment steps).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SingleStep {
    /// The reward.
    pub reward: f32,
    /// The episode ended by a report.
    pub terminated: bool,
    /// The episode reached `max_steps` without a report.
    pub truncated: bool,
    /// The episode's metrics, where it ended.
    pub stats: Option<EpisodeStats>,
}

/// One environment with its tracker and policy input.
#[derive(Debug, Clone)]
pub struct SingleEnv {
    sim: Arc<Sim>,
    layout: InputLayout,
    shape: RunShape,
    run_seed: u64,
    /// Episodes started from the run seed's stream.
    episodes_started: u64,
    episode_seed: u64,
    state: EnvState,
    tracker: Tracker,
    prev_action: Option<Action>,
    obs: Observation,
    /// `[dim]` the current policy input.
    input: Vec<f32>,
    /// The environment steps of the last step.
    turns: Vec<StepRecord>,
    /// The episode's rewards so far, summed.
    ret: f32,
}

impl SingleEnv {
    /// An environment of `kind`'s method on `sim`, at the first episode of
    /// `run_seed`'s stream.
    pub fn new(sim: Arc<Sim>, kind: InputKind, run_seed: u64) -> SingleEnv {
        let layout = InputLayout::new(kind, sim.actions(), sim.config().max_steps);
        let seed = slot_episode_seed(run_seed, 0, 0, 0);
        let state = sim.new_state(seed);
        let mut env = SingleEnv {
            shape: RunShape::new(kind, &sim),
            tracker: Tracker::new(sim.domain().num_entities()),
            input: vec![0.0; layout.dim],
            obs: Observation {
                robot_room: sim.domain().entrance,
                user_present: true,
                feedback: crate::env::act::Feedback::None,
                t: 0,
            },
            layout,
            run_seed,
            episodes_started: 0,
            episode_seed: seed,
            state,
            prev_action: None,
            turns: Vec::new(),
            ret: 0.0,
            sim,
        };
        env.reseed(run_seed);
        env
    }

    /// Starts the first episode of `run_seed`'s stream.
    pub fn reseed(&mut self, run_seed: u64) {
        self.run_seed = run_seed;
        self.episodes_started = 0;
        self.next_episode();
    }

    /// Starts the next episode of the current stream.
    pub fn next_episode(&mut self) {
        let seed = slot_episode_seed(self.run_seed, 0, 0, self.episodes_started);
        self.episodes_started += 1;
        self.start(seed);
    }

    /// Starts the episode of `seed` itself (an evaluation episode's seed,
    /// say); the stream is left where it was.
    pub fn start(&mut self, seed: u64) {
        self.episode_seed = seed;
        self.obs = self.sim.reset(&mut self.state, seed);
        self.tracker.reset();
        self.prev_action = None;
        self.turns.clear();
        self.ret = 0.0;
        self.layout
            .encode(&self.obs, &self.tracker, None, &mut self.input);
    }

    /// One step: an environment action for the joint method, a dialog
    /// decision (E informs, then report) carried out by the planner for
    /// DP+P. Refused, changing nothing, when the index is out of range or
    /// the episode is over.
    pub fn step(&mut self, index: u64) -> Result<SingleStep, SingleEnvError> {
        if self.state.is_done() {
            let how = if self.state.reported() {
                "terminated"
            } else {
                "truncated"
            };
            return Err(SingleEnvError::Finished { how });
        }
        if index >= self.shape.num_actions as u64 {
            return Err(SingleEnvError::OutOfRange {
                action: index,
                num_actions: self.shape.num_actions,
            });
        }
        self.turns.clear();
        let (reward, last) = match self.layout.kind {
            InputKind::Joint => {
                let action = self
                    .sim
                    .actions()
                    .decode(index as usize)
                    .expect("checked above");
                let step = self.step_one(action);
                (step.reward, step)
            }
            InputKind::DpP => {
                let plan =
                    DialogMacro::new(self.sim.domain(), index as usize).expect("checked above");
                let robot = self.state.robot_room();
                let (reward, last, _) = plan.carry_out(robot, |action| {
                    let step = self.step_one(action);
                    (step, self.state.robot_room())
                });
                (reward, last)
            }
        };
        self.ret += reward;
        Ok(SingleStep {
            reward,
            terminated: last.terminated,
            truncated: last.truncated,
            stats: last.done().then(|| self.state.stats()),
        })
    }

    fn step_one(&mut self, action: Action) -> crate::env::sim::Step {
        let (step, record) = step_recorded(&self.sim, &mut self.state, &mut self.tracker, action);
        self.turns.push(record);
        self.obs = step.observation;
        self.prev_action = Some(action);
        self.layout
            .encode(&self.obs, &self.tracker, self.prev_action, &mut self.input);
        step
    }

    /// `[dim]` the current policy input (after an ended episode: the input
    /// that ended it).
    pub fn input(&self) -> &[f32] {
        &self.input
    }

    /// What the robot observes now.
    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    /// The episode's hidden state.
    pub fn state(&self) -> &EnvState {
        &self.state
    }

    /// The tracker.
    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    /// The environment steps the last step took, in order.
    pub fn turns(&self) -> &[StepRecord] {
        &self.turns
    }

    /// The current episode's seed.
    pub fn episode_seed(&self) -> u64 {
        self.episode_seed
    }

    /// The episode is over.
    pub fn is_over(&self) -> bool {
        self.state.is_done()
    }

    /// The episode's rewards so far, summed (a DP+P decision's counted
    /// once, as its step's reward).
    pub fn episode_return(&self) -> f32 {
        self.ret
    }

    /// The input layout.
    pub fn layout(&self) -> &InputLayout {
        &self.layout
    }

    /// Input width and action count.
    pub fn shape(&self) -> RunShape {
        self.shape
    }

    /// The simulator.
    pub fn sim(&self) -> &Sim {
        &self.sim
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::batch::EnvBatch;
    use rand::{RngExt, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// Drives a `SingleEnv` and environment 0 of an `EnvBatch` with the
    /// same actions: the same inputs, rewards and ends, episode after
    /// episode.
    fn same_as_batch(kind: InputKind) {
        let sim = Arc::new(Sim::paper());
        let mut single = SingleEnv::new(sim.clone(), kind, 42);
        let mut batch = EnvBatch::new(sim.clone(), kind, 1, 42);
        let n = single.shape().num_actions as u64;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let mut episodes = 0;
        for _ in 0..3000 {
            assert_eq!(single.input(), batch.obs());
            let a = rng.random_range(0..n);
            let s = single.step(a).unwrap();
            match kind {
                InputKind::Joint => batch.step(&[a as u32]).unwrap(),
                InputKind::DpP => batch.step_dialog(&[a as u32]).unwrap(),
            }
            assert_eq!(s.reward, batch.rewards()[0]);
            assert_eq!(s.terminated, batch.terminated()[0]);
            assert_eq!(s.truncated, batch.truncated()[0]);
            if s.terminated || s.truncated {
                assert_eq!(single.input(), batch.final_obs());
                assert_eq!(s.stats, Some(batch.finished()[0].1));
                assert!(single.step(0).is_err());
                single.next_episode();
                episodes += 1;
            } else {
                assert!(s.stats.is_none());
            }
        }
        assert!(episodes > 50, "{episodes} episodes");
    }

    #[test]
    fn joint_episodes_are_the_batchs() {
        same_as_batch(InputKind::Joint);
    }

    #[test]
    fn dp_p_episodes_are_the_batchs() {
        same_as_batch(InputKind::DpP);
    }

    #[test]
    fn refuses_out_of_range_and_steps_after_the_end() {
        let sim = Arc::new(Sim::paper());
        let mut env = SingleEnv::new(sim.clone(), InputKind::Joint, 0);
        let a = sim.actions().len() as u64;
        assert_eq!(
            env.step(a),
            Err(SingleEnvError::OutOfRange {
                action: a,
                num_actions: a as usize
            })
        );
        let report = sim.actions().encode(Action::Report) as u64;
        let end = env.step(report).unwrap();
        assert!(end.terminated && end.stats.is_some());
        assert_eq!(env.turns().len(), 1);
        let err = env.step(report).unwrap_err();
        assert!(err.to_string().contains("terminated"), "{err}");
        env.reseed(0);
        let mut again = SingleEnv::new(sim, InputKind::Joint, 0);
        assert_eq!(env.episode_seed(), again.episode_seed());
        assert_eq!(env.step(report), again.step(report));
    }
}
