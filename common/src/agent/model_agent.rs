//! A learned policy as an evaluation [`Agent`]: the model, its recurrent
//! state and the previous action (for the input encoding), arg-max or
//! sampled. A DP+P model takes dialog decisions, carried out by the same
//! [`DialogMacro`] as in training.

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::agent::policy::{ActorCritic, RecurrentState};
use crate::agent::rollout::sample_categorical;
use crate::env::act::Action;
use crate::env::dialog::DialogMacro;
use crate::env::domain::Domain;
use crate::env::eval::Agent;
use crate::env::input::{InputKind, InputLayout};
use crate::env::seeds::policy_seed;
use crate::env::sim::{Observation, Sim};
use crate::env::tracker::Tracker;

/// A learned policy as an [`Agent`]: the model, its recurrent state and the
/// previous action (for the input encoding). Arg-max or sampled. For the
/// DP+P input the model takes dialog decisions (E informs and report) and an
/// inform about another room runs the planner first (ENV_SPEC §7); the model
/// is consulted only at decisions.
#[derive(Debug)]
pub struct ModelAgent {
    model: ActorCritic,
    layout: InputLayout,
    state: RecurrentState,
    prev_action: Option<Action>,
    start: bool,
    greedy: bool,
    rng: Xoshiro256PlusPlus,
    buf: Vec<f32>,
    /// DP+P: the dialog decision being carried out.
    pending: Option<DialogMacro>,
    domain: Arc<Domain>,
}

impl ModelAgent {
    /// Wraps `model` for the input `kind` of `sim`; `greedy` takes the
    /// arg-max action (the paper's evaluation), else samples.
    pub fn new(model: ActorCritic, sim: &Sim, kind: InputKind, greedy: bool) -> ModelAgent {
        let layout = InputLayout::new(kind, sim.actions(), sim.config().max_steps);
        ModelAgent {
            state: model.zero_state(1),
            model,
            buf: vec![0.0; layout.dim],
            layout,
            prev_action: None,
            start: true,
            greedy,
            rng: Xoshiro256PlusPlus::seed_from_u64(0),
            pending: None,
            domain: sim.domain_arc(),
        }
    }

    /// The model's choice for this observation.
    fn decide(&mut self, obs: &Observation, tracker: &Tracker) -> usize {
        self.layout
            .encode(obs, tracker, self.prev_action, &mut self.buf);
        let x = tch::Tensor::from_slice(&self.buf).view([1, self.layout.dim as i64]);
        let starts = tch::Tensor::from_slice(&[f32::from(u8::from(self.start))]);
        let (logits, _, next) = self.model.step(&x, &starts, &self.state);
        self.state = next;
        self.start = false;
        if self.greedy {
            return logits.argmax(-1, false).int64_value(&[0]) as usize;
        }
        let probs: Vec<f32> =
            Vec::try_from(logits.softmax(-1, tch::Kind::Float).flatten(0, -1)).expect("f32 logits");
        sample_categorical(&probs, self.rng.random::<f32>())
    }
}

impl Agent for ModelAgent {
    fn begin(&mut self, _first: &Observation, episode_seed: u64) {
        self.state = self.model.zero_state(1);
        self.prev_action = None;
        self.start = true;
        self.pending = None;
        self.rng = Xoshiro256PlusPlus::seed_from_u64(policy_seed(episode_seed));
    }

    fn act(&mut self, obs: &Observation, tracker: &Tracker) -> Action {
        let action = match self.layout.kind {
            InputKind::Joint => {
                let index = self.decide(obs, tracker);
                self.layout
                    .actions()
                    .decode(index)
                    .expect("the model has A outputs")
            }
            InputKind::DpP => {
                let mut plan = match self.pending.take() {
                    Some(plan) => plan,
                    None => {
                        let d = self.decide(obs, tracker);
                        DialogMacro::new(&self.domain, d).expect("the model has E + 1 outputs")
                    }
                };
                let (action, last) = plan.next(obs.robot_room);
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
