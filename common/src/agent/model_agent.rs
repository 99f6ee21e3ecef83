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
            let mut copy =
                ActorCritic::new(&config, shape.input_dim, shape.num_actions, Device::Cpu);
            copy.load_flat(&model.to_flat()).expect("same architecture");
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
