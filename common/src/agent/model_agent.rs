//! A learned policy as an evaluation [`Agent`]: the model, and one
//! conversation's memory of it ([`PolicySession`]: its recurrent state, the
//! previous action for the input encoding, arg-max or sampled, DP+P's
//! decision in progress). A DP+P model takes dialog decisions, carried out
//! by the same [`DialogMacro`] as in training. [`decide_together`] runs the
//! model once for any number of sessions: the evaluation's one session and
//! the policy server's batch are the same function.

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use tch::Tensor;

use crate::agent::policy::{ActorCritic, RecurrentState};
use crate::agent::rollout::sample_categorical;
use crate::env::act::Action;
use crate::env::dialog::DialogMacro;
use crate::env::domain::Domain;
use crate::env::eval::Agent;
use crate::env::ids::{HouseId, RoomId};
use crate::env::input::{InputKind, InputLayout};
use crate::env::seeds::policy_seed;
use crate::env::sim::{Observation, Sim};
use crate::env::tracker::Tracker;

/// One conversation with a learned policy, apart from the model: the
/// recurrent state, the previous action (for the input encoding), the
/// sampling generator, and for the DP+P input the dialog decision being
/// carried out (an inform about another room runs the planner first,
/// ENV_SPEC §7; the model is consulted only at decisions).
#[derive(Debug)]
pub struct PolicySession {
    layout: InputLayout,
    state: RecurrentState,
    prev_action: Option<Action>,
    start: bool,
    greedy: bool,
    rng: Xoshiro256PlusPlus,
    input: Vec<f32>,
    /// DP+P: the dialog decision being carried out.
    pending: Option<DialogMacro>,
    /// The robot's room this turn (where a DP+P decision starts from).
    robot_room: RoomId,
    domain: Arc<Domain>,
    /// The decisions so far, where recorded ([`PolicySession::recording`]).
    decisions: Option<Vec<Decision>>,
}

/// One decision of the model, as recorded: what a runtime that steps the
/// same network must reproduce (`learner export --trace-episodes`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Decision {
    /// The episode's first decision: the recurrent state before it is zero.
    pub start: bool,
    /// The input the model read.
    pub input: Vec<f32>,
    /// The logits it gave.
    pub logits: Vec<f32>,
    /// The index of the output taken.
    pub index: usize,
}

/// What a turn needs after [`PolicySession::begin_turn`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// The action, without the model (a DP+P decision still being carried
    /// out).
    Act(Action),
    /// A decision of the model: run [`decide_together`].
    Decide,
}

impl PolicySession {
    /// A new conversation with `model` for the input `kind` of `sim`;
    /// `greedy` takes the arg-max action (the paper's evaluation), else
    /// samples from a generator seeded with `sample_seed`.
    pub fn new(
        model: &ActorCritic,
        sim: &Sim,
        kind: InputKind,
        greedy: bool,
        sample_seed: u64,
    ) -> PolicySession {
        let layout = InputLayout::new(kind, sim.actions(), sim.config().max_steps);
        PolicySession {
            state: model.zero_state(1),
            input: vec![0.0; layout.dim],
            layout,
            prev_action: None,
            start: true,
            greedy,
            rng: Xoshiro256PlusPlus::seed_from_u64(sample_seed),
            pending: None,
            robot_room: RoomId::from_index(0),
            domain: sim.domain_arc(),
            decisions: None,
        }
    }

    /// The same session, recording every decision for
    /// [`PolicySession::take_decisions`].
    pub fn recording(mut self) -> PolicySession {
        self.decisions = Some(Vec::new());
        self
    }

    /// The decisions recorded since the last call (none unless
    /// [`PolicySession::recording`]).
    pub fn take_decisions(&mut self) -> Vec<Decision> {
        self.decisions
            .as_mut()
            .map(std::mem::take)
            .unwrap_or_default()
    }

    /// The same conversation from its start: a zero state, no previous
    /// action, no decision in progress, sampling seeded with `sample_seed`.
    pub fn restart(&mut self, model: &ActorCritic, sample_seed: u64) {
        self.state = model.zero_state(1);
        self.prev_action = None;
        self.start = true;
        self.pending = None;
        self.rng = Xoshiro256PlusPlus::seed_from_u64(sample_seed);
    }

    /// The input kind the session encodes.
    pub fn kind(&self) -> InputKind {
        self.layout.kind
    }

    /// Starts this turn's choice for `obs` (with the tracker after the
    /// previous step): the action if no decision is due, else
    /// [`Turn::Decide`] with the model's input encoded.
    pub fn begin_turn(&mut self, obs: &Observation, tracker: &Tracker) -> Turn {
        self.robot_room = obs.robot_room;
        if let Some(mut plan) = self.pending.take() {
            let (action, last) = plan.next(obs.robot_room);
            if !last {
                self.pending = Some(plan);
            }
            self.prev_action = Some(action);
            return Turn::Act(action);
        }
        self.layout
            .encode(obs, tracker, self.prev_action, &mut self.input);
        Turn::Decide
    }

    /// Ends a turn that was [`Turn::Decide`]: the model's `logits` `[A]`
    /// for this session and its next recurrent state give the action.
    fn decided(&mut self, logits: &Tensor, next: RecurrentState) -> Action {
        self.state = next;
        let start = std::mem::replace(&mut self.start, false);
        let index = if self.greedy {
            logits.argmax(-1, false).int64_value(&[]) as usize
        } else {
            let probs: Vec<f32> =
                Vec::try_from(logits.softmax(-1, tch::Kind::Float)).expect("f32 logits");
            sample_categorical(&probs, self.rng.random::<f32>())
        };
        if let Some(decisions) = &mut self.decisions {
            decisions.push(Decision {
                start,
                input: self.input.clone(),
                logits: Vec::try_from(logits).expect("f32 logits"),
                index,
            });
        }
        let action = match self.layout.kind {
            InputKind::Joint => self
                .layout
                .actions()
                .decode(index)
                .expect("the model has A outputs"),
            InputKind::DpP => {
                let mut plan =
                    DialogMacro::new(&self.domain, index).expect("the model has E + 1 outputs");
                let (action, last) = plan.next(self.robot_room);
                if !last {
                    self.pending = Some(plan);
                }
                action
            }
        };
        self.prev_action = Some(action);
        action
    }
}

/// One forward pass of `model` for every session in `sessions` (each after
/// a [`Turn::Decide`]): their inputs and states as one batch, each session's
/// action and next state taken from its row. With one session this is the
/// evaluation's step; a batch of several rounds like any batched inference
/// (rows may differ from batch-1 results in the last bits).
pub fn decide_together(model: &ActorCritic, sessions: &mut [&mut PolicySession]) -> Vec<Action> {
    if sessions.is_empty() {
        return Vec::new();
    }
    let b = sessions.len() as i64;
    let dim = sessions[0].layout.dim as i64;
    let x = Tensor::cat(
        &sessions
            .iter()
            .map(|s| Tensor::from_slice(&s.input))
            .collect::<Vec<_>>(),
        0,
    )
    .view([b, dim]);
    let starts = Tensor::from_slice(
        &sessions
            .iter()
            .map(|s| f32::from(u8::from(s.start)))
            .collect::<Vec<_>>(),
    );
    let cat = |part: fn(&RecurrentState) -> &Tensor| {
        Tensor::cat(
            &sessions.iter().map(|s| part(&s.state)).collect::<Vec<_>>(),
            1,
        )
    };
    let state = RecurrentState {
        actor: tch::nn::LSTMState((cat(|s| &s.actor.0.0), cat(|s| &s.actor.0.1))),
        critic: tch::nn::LSTMState((cat(|s| &s.critic.0.0), cat(|s| &s.critic.0.1))),
    };
    let (logits, next) = model.act_step(&x, &starts, &state);
    sessions
        .iter_mut()
        .enumerate()
        .map(|(i, s)| {
            let i = i as i64;
            let row = |t: &Tensor| t.narrow(1, i, 1).contiguous();
            let next = RecurrentState {
                actor: tch::nn::LSTMState((row(&next.actor.0.0), row(&next.actor.0.1))),
                critic: tch::nn::LSTMState((row(&next.critic.0.0), row(&next.critic.0.1))),
            };
            s.decided(&logits.get(i), next)
        })
        .collect()
}

/// A learned policy as an [`Agent`]: the model and one [`PolicySession`],
/// begun afresh for every episode (sampling seeded by the episode).
#[derive(Debug)]
pub struct ModelAgent {
    model: ActorCritic,
    session: PolicySession,
}

impl ModelAgent {
    /// Wraps `model` for the input `kind` of `sim`; `greedy` takes the
    /// arg-max action (the paper's evaluation), else samples.
    pub fn new(model: ActorCritic, sim: &Sim, kind: InputKind, greedy: bool) -> ModelAgent {
        ModelAgent {
            session: PolicySession::new(&model, sim, kind, greedy, 0),
            model,
        }
    }
}

impl ModelAgent {
    /// The same agent, recording every decision of the model.
    pub fn recording(mut self) -> ModelAgent {
        self.session = self.session.recording();
        self
    }

    /// The decisions recorded since the last call, in the order taken.
    pub fn take_decisions(&mut self) -> Vec<Decision> {
        self.session.take_decisions()
    }
}

impl Agent for ModelAgent {
    fn begin(&mut self, _first: &Observation, _house: HouseId, episode_seed: u64) {
        self.session.restart(&self.model, policy_seed(episode_seed));
    }

    fn act(&mut self, obs: &Observation, tracker: &Tracker) -> Action {
        match self.session.begin_turn(obs, tracker) {
            Turn::Act(action) => action,
            Turn::Decide => decide_together(&self.model, &mut [&mut self.session])[0],
        }
    }
}

#[cfg(test)]
mod tests {
    use tch::{Device, Tensor};

    use super::*;
    use crate::agent::policy::PolicyConfig;
    use crate::env::batch::EnvBatch;
    use crate::env::eval::run_episode;
    use crate::env::input::RunShape;
    use crate::env::seeds::train_episode_seed;
    use crate::env::sim::EpisodeStats;

    /// The episode the training batch plays for environment 0 of `run_seed`
    /// when DP+P's decisions are the model's arg-max: its statistics, its
    /// return and how many decisions it took.
    fn batch_episode(
        model: &ActorCritic,
        sim: &Arc<Sim>,
        run_seed: u64,
    ) -> (EpisodeStats, f32, usize) {
        let dim = RunShape::new(InputKind::DpP, sim).input_dim as i64;
        let mut batch = EnvBatch::new(sim.clone(), InputKind::DpP, 1, run_seed);
        let mut state = model.zero_state(1);
        let (mut ret, mut decisions) = (0.0, 0);
        for t in 0.. {
            let x = Tensor::from_slice(batch.obs()).view([1, dim]);
            let starts = Tensor::from_slice(&[if t == 0 { 1.0f32 } else { 0.0 }]);
            let (logits, _, next) = model.step(&x, &starts, &state);
            state = next;
            let d = logits.argmax(-1, false).int64_value(&[0]) as u32;
            batch.step_dialog(&[d]).expect("E + 1 decisions");
            decisions += 1;
            ret += batch.rewards()[0];
            if let Some(&(_, stats)) = batch.finished().first() {
                return (stats, ret, decisions);
            }
        }
        unreachable!("episodes end by max_steps")
    }

    #[test]
    fn dpp_evaluation_plays_the_same_episode_as_the_training_batch() {
        let sim = Arc::new(Sim::paper());
        let shape = RunShape::new(InputKind::DpP, &sim);
        let config = PolicyConfig::default();
        let mut navigated = 0;
        for seed in 0..24u64 {
            let model = ActorCritic::new_seeded(
                &config,
                shape.input_dim,
                shape.num_actions,
                Device::Cpu,
                seed,
            );
            // The same weights for the evaluation (other tests may draw from
            // torch's global generator meanwhile: copy, never re-draw).
            let copy = model.cpu_copy();
            let (stats, ret, decisions) = batch_episode(&model, &sim, seed);
            let mut agent = ModelAgent::new(copy, &sim, InputKind::DpP, true);
            let mut eval_ret = 0.0;
            let (_, eval_stats) =
                run_episode(&sim, &mut agent, train_episode_seed(seed, 0, 0), |_, s| {
                    eval_ret += s.reward
                });
            assert_eq!(stats, eval_stats, "seed {seed}");
            assert!(
                (ret - eval_ret).abs() < 1e-4,
                "seed {seed}: {ret} vs {eval_ret}"
            );
            navigated += usize::from(stats.length as usize > decisions);
        }
        // The comparison covered planner macros, not only local acts.
        assert!(navigated > 0, "no episode used the planner");
    }
}
