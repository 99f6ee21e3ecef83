//! The RecurrentPPO update: one rollout of trajectory chunks in, one new
//! policy version out. Transport-agnostic: it sees chunks, never how they
//! arrived.
//!
//! Training replays each environment's sequence from the chunk's stored
//! initial state (zeroed at episode starts inside the sequence), through
//! the same masked recurrent forward the rollout used. Minibatches are whole
//! environment sequences (`minibatch_size / n_steps` of them), reshuffled
//! every epoch by the learner's own generator.

use std::time::Instant;

use dialnav_common::agent::policy::{ActorCritic, PolicyConfig, RecurrentState};
use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::optim::Adam;
use crate::ppo::{
    PpoConfig, clip_fraction_and_kl, clipped_surrogate_loss, compute_gae, entropy,
    explained_variance, normalize_advantages, value_loss,
};

/// What one update measured (means over its minibatches).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UpdateStats {
    /// The version the update produced.
    pub policy_version: u64,
    /// Clipped surrogate loss.
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Mean entropy of the policy.
    pub entropy: f64,
    /// Approximate KL between behaviour and updated policy.
    pub approx_kl: f64,
    /// Fraction of ratios outside the clip range.
    pub clip_fraction: f64,
    /// Explained variance of the rollout's values.
    pub explained_variance: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Seconds the update took.
    pub update_seconds: f64,
    /// The learning rate the update used.
    pub learning_rate: f64,
    /// The entropy weight the update used.
    pub ent_coef: f64,
}

/// The learner's model, optimiser and counters.
#[derive(Debug)]
pub struct Learner {
    model: ActorCritic,
    opt: Adam,
    ppo: PpoConfig,
    /// The entropy weight of the next update (`ppo.ent_coef` until scheduled).
    ent_coef: f64,
    version: PolicyVersion,
    rng: Xoshiro256PlusPlus,
}

impl Learner {
    /// A fresh learner; the weights are drawn from torch's generator seeded
    /// with `seed`.
    pub fn new(
        policy: &PolicyConfig,
        ppo: &PpoConfig,
        input_dim: usize,
        num_actions: usize,
        seed: u64,
    ) -> Learner {
        let mut model = ActorCritic::new_seeded(policy, input_dim, num_actions, Device::Cpu, seed);
        model.set_bf16(ppo.bf16);
        let params = model.var_store().variables().into_iter().collect();
        Learner {
            opt: Adam::new(params, ppo.learning_rate, ppo.adam_eps),
            model,
            ppo: ppo.clone(),
            ent_coef: ppo.ent_coef,
            version: PolicyVersion(0),
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x006c_6561_726e),
        }
    }

    /// The model being trained.
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// Mutable model (checkpoint loading).
    pub fn model_mut(&mut self) -> &mut ActorCritic {
        &mut self.model
    }

    /// The optimiser.
    pub fn optimizer(&self) -> &Adam {
        &self.opt
    }

    /// Mutable optimiser (checkpoint loading).
    pub fn optimizer_mut(&mut self) -> &mut Adam {
        &mut self.opt
    }

    /// Sets the entropy weight of the following updates (its schedule).
    pub fn set_ent_coef(&mut self, ent_coef: f64) {
        self.ent_coef = ent_coef;
    }

    /// The current policy version.
    pub fn version(&self) -> PolicyVersion {
        self.version
    }

    /// The minibatch generator's state (for checkpoints).
    pub fn rng(&self) -> &Xoshiro256PlusPlus {
        &self.rng
    }

    /// Restores version and generator (checkpoint loading).
    pub fn restore_counters(&mut self, version: PolicyVersion, rng: Xoshiro256PlusPlus) {
        self.version = version;
        self.rng = rng;
    }

    /// One PPO update on a rollout chunk; returns its statistics.
    pub fn update(&mut self, chunk: &TrajectoryChunk) -> UpdateStats {
        let start = Instant::now();
        let (t_len, b, dim) = (
            chunk.n_steps as i64,
            chunk.num_envs as i64,
            chunk.obs_dim as i64,
        );
        let p = &self.ppo;
        let (adv, returns) = compute_gae(
            &chunk.rewards,
            &chunk.values,
            &chunk.episode_ends(),
            &chunk.truncation_values,
            &chunk.last_values,
            p.gamma as f32,
            p.gae_lambda as f32,
        );
        let ev = explained_variance(&chunk.values, &returns);
        let tb = |v: &[f32]| Tensor::from_slice(v).view([t_len, b]);
        let obs = Tensor::from_slice(&chunk.obs).view([t_len, b, dim]);
        let actions = Tensor::from_slice(
            &chunk
                .actions
                .iter()
                .map(|&a| i64::from(a))
                .collect::<Vec<_>>(),
        )
        .view([t_len, b]);
        let old_log_probs = tb(&chunk.log_probs);
        let adv = tb(&adv);
        let returns = tb(&returns);
        let hidden = (chunk.initial_state[0].len() as i64) / b;
        let init = RecurrentState::from_vecs(&chunk.initial_state, b, hidden);
        let envs_per_mb = (p.minibatch_size / chunk.n_steps).clamp(1, chunk.num_envs);

        let mut sums = [0.0f64; 6];
        let mut count = 0.0;
        let mut order: Vec<i64> = (0..b).collect();
        for _ in 0..p.n_epochs {
            order.shuffle(&mut self.rng);
            for mb in order.chunks(envs_per_mb) {
                let idx = Tensor::from_slice(mb);
                let pick = |t: &Tensor| t.index_select(1, &idx);
                let state = RecurrentState {
                    actor: tch::nn::LSTMState((pick(&init.actor.0.0), pick(&init.actor.0.1))),
                    critic: tch::nn::LSTMState((pick(&init.critic.0.0), pick(&init.critic.0.1))),
                };
                let mb_starts: Vec<bool> = (0..chunk.n_steps)
                    .flat_map(|t| mb.iter().map(move |&j| (t, j as usize)))
                    .map(|(t, j)| chunk.episode_starts[t * chunk.num_envs + j])
                    .collect();
                let (out, _) = self
                    .model
                    .forward_with(&pick(&obs), &mb_starts, &state, p.sequence);
                let mask = Tensor::ones([t_len, mb.len() as i64], (Kind::Float, Device::Cpu));
                let log_p = out
                    .logits
                    .log_softmax(-1, Kind::Float)
                    .gather(-1, &pick(&actions).unsqueeze(-1), false)
                    .squeeze_dim(-1);
                let old = pick(&old_log_probs);
                let mut a = pick(&adv);
                if p.normalize_advantage {
                    a = normalize_advantages(&a, &mask);
                }
                let pg = clipped_surrogate_loss(&log_p, &old, &a, p.clip_range, &mask);
                let vl = value_loss(&out.values, &pick(&returns), &mask);
                let ent = entropy(&out.logits, &mask);
                let loss = &pg + &vl * p.vf_coef - &ent * self.ent_coef;
                self.opt.zero_grad();
                loss.backward();
                let grad_norm = self.opt.clip_grad_norm(p.max_grad_norm);
                self.opt.step();
                let (clip_fraction, kl) = clip_fraction_and_kl(&log_p, &old, p.clip_range, &mask);
                let scalar = |t: &Tensor| f64::try_from(t.detach()).unwrap_or(f64::NAN);
                for (s, v) in sums.iter_mut().zip([
                    scalar(&pg),
                    scalar(&vl),
                    scalar(&ent),
                    kl,
                    clip_fraction,
                    grad_norm,
                ]) {
                    *s += v;
                }
                count += 1.0;
            }
        }
        self.version = self.version.next();
        UpdateStats {
            learning_rate: self.opt.learning_rate(),
            ent_coef: self.ent_coef,
            policy_version: self.version.0,
            policy_loss: sums[0] / count,
            value_loss: sums[1] / count,
            entropy: sums[2] / count,
            approx_kl: sums[3] / count,
            clip_fraction: sums[4] / count,
            explained_variance: ev,
            grad_norm: sums[5] / count,
            update_seconds: start.elapsed().as_secs_f64(),
        }
    }
}
