//! The RecurrentPPO update: one rollout of trajectory chunks in, one new
//! policy version out. Transport-agnostic: it sees chunks, never how they
//! arrived.
//!
//! Training replays each environment's sequence from the chunk's stored
//! initial state (zeroed at episode starts inside the sequence), through
//! the same masked recurrent forward the rollout used. Minibatches are whole
//! environment sequences (`minibatch_size / n_steps` of them), reshuffled
//! every epoch by the learner's own generator. With `ppo.bptt_steps = K`
//! (truncated back-propagation through time) each sequence is first cut
//! into segments of K steps, each starting from the state the current
//! network reaches there (one no-grad pass over the chunk when the update
//! starts), so gradients stop at segment edges while the state carries
//! across them; minibatches are then `minibatch_size / K` segments.
//!
//! The model, Adam's moments and every tensor of the update live on the
//! learner's device (`--device`); a chunk's data moves there once per
//! update (on the CPU that move copies nothing).

use std::time::Instant;

use dialnav_common::agent::policy::{
    ActorCritic, ActorNetwork, CriticNetwork, PolicyConfig, RecurrentState,
};
use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk};
use dialnav_common::agent::sequence::SequenceMethod;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::train::optim::Adam;
use crate::train::ppo::{
    AdvantageEstimator, PpoConfig, PpoRatio, clip_fraction_and_kl, clipped_surrogate_loss,
    compute_gae, compute_vtrace, entropy, exceeds_target_kl, explained_variance,
    normalize_advantages, proximal_advantages, value_loss,
};

/// A chunk's observations `[T, B, dim]`, actions `[T, B]` and initial
/// recurrent state, on the learner's device.
struct ChunkTensors {
    obs: Tensor,
    actions: Tensor,
    init: RecurrentState,
}

impl ChunkTensors {
    fn new(chunk: &TrajectoryChunk, device: Device) -> ChunkTensors {
        let (t_len, b, dim) = (
            chunk.n_steps as i64,
            chunk.num_envs as i64,
            chunk.obs_dim as i64,
        );
        let obs = Tensor::from_slice(&chunk.obs)
            .view([t_len, b, dim])
            .to_device(device);
        let actions: Vec<i64> = chunk.actions.iter().map(|&a| i64::from(a)).collect();
        let actions = Tensor::from_slice(&actions)
            .view([t_len, b])
            .to_device(device);
        let hidden = (chunk.initial_state[0].len() as i64) / b;
        let init = RecurrentState::from_vecs(&chunk.initial_state, b, hidden);
        let on_device = |s: &tch::nn::LSTMState| {
            tch::nn::LSTMState((s.0.0.to_device(device), s.0.1.to_device(device)))
        };
        ChunkTensors {
            obs,
            actions,
            init: RecurrentState {
                actor: on_device(&init.actor),
                critic: on_device(&init.critic),
            },
        }
    }
}

/// What an update trains a chunk towards, each `[T, B]` time-major.
struct Estimate {
    /// The advantages of the policy the ratio is taken against.
    advantages: Vec<f32>,
    /// The critic's targets.
    targets: Vec<f32>,
    /// The values the targets are measured against (explained variance).
    baseline: Vec<f32>,
    /// The log-probabilities of the chunk's actions that the PPO ratio is
    /// taken against: the behaviour policy's or, decoupled, the learner's at
    /// the start of the update.
    ratio_log_probs: Vec<f32>,
}

/// A `[T, B]` tensor's values, as f32 on the CPU, time-major.
fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1))
        .expect("a float tensor")
}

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
    /// Gradient norm before clipping (mean over the optimizer steps).
    pub grad_norm: f64,
    /// Epochs begun: `ppo.n_epochs` unless `ppo.target_kl` stopped them.
    pub epochs: u64,
    /// Optimizer steps taken (minibatches × epochs without `target_kl`).
    pub optimizer_steps: u64,
    /// Seconds the update took.
    pub update_seconds: f64,
    /// The learning rate the update used.
    pub learning_rate: f64,
    /// The entropy weight the update used.
    pub ent_coef: f64,
    /// Where the update's time went.
    #[serde(flatten)]
    pub phases: UpdatePhases,
}

/// How long each phase of an update took, in seconds, summed over its
/// minibatches (on the CPU, where torch's calls return when done). With
/// `ppo.parallel_networks` the actor's and the critic's passes overlap, so
/// the phases add up to more than `update_seconds`; with a shared LSTM the
/// one forward and backward count as the actor's.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct UpdatePhases {
    /// The chunk onto the device, the no-grad forward of V-trace or the
    /// decoupled ratio, advantages and targets, and picking each minibatch.
    pub prepare_seconds: f64,
    /// The actor's forward pass and its loss.
    pub actor_forward_seconds: f64,
    /// The actor's backward pass.
    pub actor_backward_seconds: f64,
    /// The critic's forward pass and its loss.
    pub critic_forward_seconds: f64,
    /// The critic's backward pass.
    pub critic_backward_seconds: f64,
    /// Gradient clipping and Adam's step.
    pub optimizer_seconds: f64,
}

impl UpdatePhases {
    /// Adds one minibatch's passes.
    fn add(&mut self, actor: &PassSeconds, critic: &PassSeconds) {
        self.actor_forward_seconds += actor.forward;
        self.actor_backward_seconds += actor.backward;
        self.critic_forward_seconds += critic.forward;
        self.critic_backward_seconds += critic.backward;
    }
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
    /// With `ppo.parallel_networks`, the one long-lived thread the critic's
    /// passes run on, so that its torch thread count and its oneDNN and
    /// allocator caches last from pass to pass (a thread spawned per pass
    /// would start them cold, and the critic's passes would run slower than
    /// the actor's).
    critic_thread: Option<rayon::ThreadPool>,
}

impl Learner {
    /// A fresh learner on `device`; the weights are drawn from torch's CPU
    /// generator seeded with `seed` (so the same seed starts from the same
    /// weights on every device), then moved to `device`, where Adam's
    /// moments are created. `ppo.bf16 = "auto"` is resolved here, against
    /// `device` and this machine's CPU flags ([`Bf16::resolve_with`]).
    ///
    /// [`Bf16::resolve_with`]: crate::train::ppo::Bf16::resolve_with
    pub fn new(
        policy: &PolicyConfig,
        ppo: &PpoConfig,
        input_dim: usize,
        num_actions: usize,
        seed: u64,
        device: Device,
    ) -> Learner {
        let mut model = ActorCritic::new_seeded(policy, input_dim, num_actions, Device::Cpu, seed);
        if device != Device::Cpu {
            model.var_store_mut().set_device(device);
        }
        model.set_bf16(
            ppo.bf16
                .resolve_with(device, crate::train::device::this_cpu_has_bf16),
        );
        let params = model.var_store().variables().into_iter().collect();
        Learner {
            opt: Adam::new(params, ppo.learning_rate, ppo.adam_eps),
            model,
            ppo: ppo.clone(),
            ent_coef: ppo.ent_coef,
            version: PolicyVersion(0),
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x006c_6561_726e),
            critic_thread: ppo
                .networks_in_parallel()
                .then(|| critic_thread(ppo.threads_per_pass()))
                .flatten(),
        }
    }

    /// The device the model, the optimizer and the update live on.
    pub fn device(&self) -> Device {
        self.model.var_store().device()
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

    /// The current policy's log-probabilities of the chunk's actions and
    /// its values, `[T, B]`, over the whole chunk (one no-grad forward of
    /// each network; at once on two threads with `ppo.parallel_networks`).
    fn current_policy_on(
        &self,
        chunk: &TrajectoryChunk,
        obs: &Tensor,
        actions: &Tensor,
        init: &RecurrentState,
    ) -> (Vec<f32>, Vec<f32>) {
        let method = self.ppo.sequence;
        let log_p_of = |logits: &Tensor| {
            logits
                .log_softmax(-1, Kind::Float)
                .gather(-1, &actions.unsqueeze(-1), false)
                .squeeze_dim(-1)
        };
        let Some((actor, critic)) = self.model.networks() else {
            return tch::no_grad(|| {
                let (out, _) = self
                    .model
                    .forward_with(obs, &chunk.episode_starts, init, method);
                (to_vec(&log_p_of(&out.logits)), to_vec(&out.values))
            });
        };
        let starts = chunk.episode_starts.as_slice();
        let (critic_obs, critic_state) = (obs.shallow_clone(), handle(&init.critic));
        run_both(
            self.critic_thread.as_ref(),
            || {
                tch::no_grad(|| {
                    let (logits, _) = actor.logits(obs, starts, &init.actor, method);
                    to_vec(&log_p_of(&logits))
                })
            },
            move || {
                tch::no_grad(|| {
                    let (values, _) = critic.values(&critic_obs, starts, &critic_state, method);
                    to_vec(&values)
                })
            },
        )
    }

    /// What an update trains `chunk` towards (its observations, actions and
    /// initial state already on the device): `ppo.advantages`' advantages and
    /// value targets, the values they are measured against (the behaviour
    /// critic's for GAE, the current critic's for V-trace), and the
    /// log-probabilities `ppo.ratio` takes the PPO ratio against.
    fn estimate(
        &self,
        chunk: &TrajectoryChunk,
        obs: &Tensor,
        actions: &Tensor,
        init: &RecurrentState,
    ) -> Estimate {
        let p = &self.ppo;
        let current = match (p.estimator(), p.ppo_ratio()) {
            (AdvantageEstimator::Gae, PpoRatio::Behaviour) => None,
            _ => Some(self.current_policy_on(chunk, obs, actions, init)),
        };
        let (advantages, targets, baseline) = match (p.estimator(), &current) {
            (AdvantageEstimator::Vtrace, Some((log_p, values))) => {
                let log_rhos: Vec<f32> = log_p
                    .iter()
                    .zip(&chunk.log_probs)
                    .map(|(a, b)| a - b)
                    .collect();
                let (adv, targets) = compute_vtrace(
                    &chunk.rewards,
                    values,
                    &chunk.episode_ends(),
                    &chunk.truncation_values,
                    &chunk.last_values,
                    &log_rhos,
                    p.gamma as f32,
                    p.gae_lambda as f32,
                    p.vtrace_rho_bar as f32,
                    p.vtrace_c_bar as f32,
                );
                (adv, targets, values.clone())
            }
            _ => {
                let (adv, returns) = compute_gae(
                    &chunk.rewards,
                    &chunk.values,
                    &chunk.episode_ends(),
                    &chunk.truncation_values,
                    &chunk.last_values,
                    p.gamma as f32,
                    p.gae_lambda as f32,
                );
                (adv, returns, chunk.values.clone())
            }
        };
        match (p.ppo_ratio(), current) {
            (PpoRatio::Decoupled, Some((log_prox, _))) => Estimate {
                // V-trace's advantages carry π_prox / μ's truncated weight
                // already; GAE's get it here.
                advantages: match p.estimator() {
                    AdvantageEstimator::Gae => proximal_advantages(
                        &advantages,
                        &log_prox,
                        &chunk.log_probs,
                        p.vtrace_rho_bar as f32,
                    ),
                    AdvantageEstimator::Vtrace => advantages,
                },
                targets,
                baseline,
                ratio_log_probs: log_prox,
            },
            _ => Estimate {
                advantages,
                targets,
                baseline,
                ratio_log_probs: chunk.log_probs.clone(),
            },
        }
    }

    /// `chunk` ready for its minibatches: its data moved to the device once
    /// (every minibatch picks from it; a no-op on the CPU) with its
    /// advantages and targets, cut into `ppo.bptt_steps` segments where set,
    /// and the explained variance of its values.
    fn prepare(&self, chunk: &TrajectoryChunk) -> (Rollout, f64) {
        let (mut rollout, ev) = self.prepare_whole(chunk);
        if let Some(k) = self.ppo.bptt_steps
            && rollout.steps / k > 1
        {
            let states = self.window_states(&rollout, k);
            rollout = rollout.into_segments(k, states);
        }
        (rollout, ev)
    }

    /// The recurrent state at the first step of each window of `k` steps of
    /// `rollout` (whole sequences), window by window from the chunk's
    /// initial state: one no-grad pass of each network under the current
    /// weights (the two at once with `ppo.parallel_networks`), so each state
    /// is what the rollout's own would be under them.
    fn window_states(&self, rollout: &Rollout, k: usize) -> Vec<RecurrentState> {
        let (b, windows) = (rollout.columns, rollout.steps / k);
        let starts: Vec<Vec<bool>> = (0..windows)
            .map(|w| rollout.starts[w * k * b..(w + 1) * k * b].to_vec())
            .collect();
        let (obs, init) = (&rollout.tensors.obs, &rollout.tensors.init);
        let window = |t: &Tensor, w: usize| t.narrow(0, (w * k) as i64, k as i64);
        let method = SequenceMethod::Packed;
        fn last<S>(out: Option<S>) -> S {
            out.expect("the packed run gives the final state")
        }
        let Some((actor, critic)) = self.model.networks() else {
            let init = RecurrentState {
                actor: handle(&init.actor),
                critic: handle(&init.critic),
            };
            return chained(init, windows, |w, state| {
                last(
                    self.model
                        .forward_with(&window(obs, w), &starts[w], state, method)
                        .1,
                )
            });
        };
        let (critic_obs, critic_init) = (obs.shallow_clone(), handle(&init.critic));
        let critic_starts = starts.clone();
        let (actor_states, critic_states) = run_both(
            self.critic_thread.as_ref(),
            || {
                chained(handle(&init.actor), windows, |w, state| {
                    last(actor.logits(&window(obs, w), &starts[w], state, method).1)
                })
            },
            move || {
                chained(critic_init, windows, |w, state| {
                    let x = critic_obs.narrow(0, (w * k) as i64, k as i64);
                    last(critic.values(&x, &critic_starts[w], state, method).1)
                })
            },
        );
        actor_states
            .into_iter()
            .zip(critic_states)
            .map(|(actor, critic)| RecurrentState { actor, critic })
            .collect()
    }

    /// [`Learner::prepare`] without cutting the rollout into segments.
    fn prepare_whole(&self, chunk: &TrajectoryChunk) -> (Rollout, f64) {
        let (t_len, b) = (chunk.n_steps as i64, chunk.num_envs as i64);
        let device = self.device();
        let tb = |v: &[f32]| Tensor::from_slice(v).view([t_len, b]).to_device(device);
        let tensors = ChunkTensors::new(chunk, device);
        let e = self.estimate(chunk, &tensors.obs, &tensors.actions, &tensors.init);
        let rollout = Rollout {
            old_log_probs: tb(&e.ratio_log_probs),
            advantages: tb(&e.advantages),
            returns: tb(&e.targets),
            tensors,
            starts: chunk.episode_starts.clone(),
            steps: chunk.n_steps,
            columns: chunk.num_envs,
        };
        (rollout, explained_variance(&e.baseline, &e.targets))
    }

    /// One PPO update on a rollout chunk; returns its statistics.
    pub fn update(&mut self, chunk: &TrajectoryChunk) -> UpdateStats {
        let start = Instant::now();
        let mut phases = UpdatePhases::default();
        let (rollout, ev) = self.prepare(chunk);
        let envs_per_mb = (self.ppo.minibatch_size / rollout.steps).clamp(1, rollout.columns);
        phases.prepare_seconds += start.elapsed().as_secs_f64();

        // Means over the minibatches measured; the gradient norm over those stepped.
        let (mut sums, mut measured) = ([0.0f64; 5], 0.0);
        let (mut grad_norms, mut steps) = (0.0, 0.0);
        let mut order: Vec<i64> = (0..rollout.columns as i64).collect();
        let mut epochs = 0;
        'epochs: for _ in 0..self.ppo.n_epochs {
            order.shuffle(&mut self.rng);
            epochs += 1;
            for mb in order.chunks(envs_per_mb) {
                let picked = Instant::now();
                let batch = rollout.minibatch(mb, self.ppo.normalize_advantage);
                phases.prepare_seconds += picked.elapsed().as_secs_f64();
                self.opt.zero_grad();
                let (actor, critic) = self.backward(&batch);
                phases.add(&actor.seconds, &critic.seconds);
                for (s, v) in sums.iter_mut().zip([
                    actor.policy_loss,
                    critic.value_loss,
                    actor.entropy,
                    actor.approx_kl,
                    actor.clip_fraction,
                ]) {
                    *s += v;
                }
                measured += 1.0;
                if exceeds_target_kl(actor.approx_kl, self.ppo.target_kl) {
                    break 'epochs; // this minibatch's step is not taken
                }
                let stepped = Instant::now();
                grad_norms += self.opt.clip_grad_norm(self.ppo.max_grad_norm);
                self.opt.step();
                phases.optimizer_seconds += stepped.elapsed().as_secs_f64();
                steps += 1.0;
            }
        }
        self.version = self.version.next();
        UpdateStats {
            learning_rate: self.opt.learning_rate(),
            ent_coef: self.ent_coef,
            policy_version: self.version.0,
            policy_loss: sums[0] / measured,
            value_loss: sums[1] / measured,
            entropy: sums[2] / measured,
            approx_kl: sums[3] / measured,
            clip_fraction: sums[4] / measured,
            explained_variance: ev,
            grad_norm: if steps > 0.0 { grad_norms / steps } else { 0.0 },
            epochs,
            optimizer_steps: steps as u64,
            update_seconds: start.elapsed().as_secs_f64(),
            phases,
        }
    }

    /// One minibatch's losses, back-propagated into the gradients (zeroed
    /// by the caller; neither clipped nor stepped). Separate networks: the
    /// actor's pass (the clipped surrogate minus the entropy bonus) and the
    /// critic's (the weighted value loss) touch disjoint variables, so they
    /// run one after the other or, with `ppo.parallel_networks`, at once on
    /// two threads — the same gradients either way. A shared LSTM: one
    /// forward over both heads and one backward of the summed loss.
    fn backward(&self, mb: &Minibatch) -> (ActorPass, CriticPass) {
        let p = &self.ppo;
        let ent_coef = self.ent_coef;
        let Some((actor, critic)) = self.model.networks() else {
            return shared_pass(&self.model, mb, p, ent_coef);
        };
        let critic_inputs = CriticInputs {
            obs: mb.obs.shallow_clone(),
            state: handle(&mb.state.critic),
            returns: mb.returns.shallow_clone(),
        };
        let starts = mb.starts.as_slice();
        let (vf_coef, method) = (p.vf_coef, p.sequence);
        run_both(
            self.critic_thread.as_ref(),
            || actor_pass(&actor, mb, p, ent_coef),
            move || critic_pass(&critic, &critic_inputs, starts, vf_coef, method),
        )
    }
}

/// One minibatch on the learner's device: whole environment sequences of
/// the chunk, `[T, b]` each (`obs` `[T, b, dim]`).
struct Minibatch {
    obs: Tensor,
    /// `[T, b]` row-major: an episode starts on that step.
    starts: Vec<bool>,
    state: RecurrentState,
    actions: Tensor,
    /// The log-probabilities the ratio is taken against.
    old_log_probs: Tensor,
    /// Normalised where `ppo.normalize_advantage` says so.
    advantages: Tensor,
    returns: Tensor,
}

/// A chunk ready for its minibatches, on the learner's device: its
/// tensors and what the update trains it towards, `[T, B]` — or, cut into
/// truncated-BPTT segments, `[K, B·T/K]`, column `w·B + b` the `w`-th
/// segment of environment `b`.
struct Rollout {
    tensors: ChunkTensors,
    old_log_probs: Tensor,
    advantages: Tensor,
    returns: Tensor,
    /// `[steps, columns]` row-major: an episode starts on that step.
    starts: Vec<bool>,
    /// Steps per column.
    steps: usize,
    /// Sequences (environments, or segments) side by side.
    columns: usize,
}

impl Rollout {
    /// The rollout cut into segments of `k` steps (`k` divides its
    /// steps), the `w`-th segment of each environment starting from
    /// `states[w]` ([`Learner::window_states`]); no gradient crosses a
    /// segment edge.
    fn into_segments(self, k: usize, states: Vec<RecurrentState>) -> Rollout {
        let (t_len, b) = (self.steps, self.columns);
        let windows = t_len / k;
        let ChunkTensors { obs, actions, .. } = self.tensors;
        let cat = |parts: Vec<&Tensor>| Tensor::cat(&parts, 1);
        let init = RecurrentState {
            actor: tch::nn::LSTMState((
                cat(states.iter().map(|s| &s.actor.0.0).collect()),
                cat(states.iter().map(|s| &s.actor.0.1).collect()),
            )),
            critic: tch::nn::LSTMState((
                cat(states.iter().map(|s| &s.critic.0.0).collect()),
                cat(states.iter().map(|s| &s.critic.0.1).collect()),
            )),
        };
        let (k64, w64, b64) = (k as i64, windows as i64, b as i64);
        // [T, B, ...] → [W, K, B, ...] → [K, W, B, ...] → [K, W·B, ...].
        let segments = |t: &Tensor| {
            let mut shape = t.size();
            let rest = shape.split_off(2);
            let mut split = vec![w64, k64, b64];
            split.extend(&rest);
            let mut permute: Vec<i64> = vec![1, 0, 2];
            permute.extend((3..3 + rest.len() as i64).collect::<Vec<_>>());
            let mut merged = vec![k64, w64 * b64];
            merged.extend(&rest);
            t.view(split.as_slice())
                .permute(permute.as_slice())
                .reshape(merged.as_slice())
        };
        let starts = (0..k)
            .flat_map(|step| (0..windows).flat_map(move |w| (0..b).map(move |env| (w, step, env))))
            .map(|(w, step, env)| self.starts[(w * k + step) * b + env])
            .collect();
        Rollout {
            tensors: ChunkTensors {
                obs: segments(&obs),
                actions: segments(&actions),
                init,
            },
            old_log_probs: segments(&self.old_log_probs),
            advantages: segments(&self.advantages),
            returns: segments(&self.returns),
            starts,
            steps: k,
            columns: windows * b,
        }
    }

    /// The minibatch of columns `envs` (whole sequences), its advantages
    /// normalised over it where `normalize` says so.
    fn minibatch(&self, envs: &[i64], normalize: bool) -> Minibatch {
        let ChunkTensors { obs, actions, init } = &self.tensors;
        let idx = Tensor::from_slice(envs).to_device(obs.device());
        let pick = |t: &Tensor| t.index_select(1, &idx);
        let pick_state = |s: &tch::nn::LSTMState| tch::nn::LSTMState((pick(&s.0.0), pick(&s.0.1)));
        let mut advantages = pick(&self.advantages);
        if normalize {
            advantages = normalize_advantages(&advantages, &Tensor::ones_like(&advantages));
        }
        Minibatch {
            obs: pick(obs),
            starts: (0..self.steps)
                .flat_map(|t| envs.iter().map(move |&j| t * self.columns + j as usize))
                .map(|i| self.starts[i])
                .collect(),
            state: RecurrentState {
                actor: pick_state(&init.actor),
                critic: pick_state(&init.critic),
            },
            actions: pick(actions),
            old_log_probs: pick(&self.old_log_probs),
            advantages,
            returns: pick(&self.returns),
        }
    }
}

/// What the critic's pass reads, as handles its thread owns.
struct CriticInputs {
    obs: Tensor,
    state: tch::nn::LSTMState,
    returns: Tensor,
}

/// A second handle on a recurrent state.
fn handle(s: &tch::nn::LSTMState) -> tch::nn::LSTMState {
    tch::nn::LSTMState((s.0.0.shallow_clone(), s.0.1.shallow_clone()))
}

/// How long one network's pass over a minibatch took.
#[derive(Debug, Clone, Copy, Default)]
struct PassSeconds {
    forward: f64,
    backward: f64,
}

/// What the actor's pass over a minibatch measured.
struct ActorPass {
    policy_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_fraction: f64,
    seconds: PassSeconds,
}

/// What the critic's pass over a minibatch measured.
struct CriticPass {
    value_loss: f64,
    seconds: PassSeconds,
}

/// A loss's value as f64 (NaN if it is not a scalar).
fn scalar(t: &Tensor) -> f64 {
    f64::try_from(t.detach()).unwrap_or(f64::NAN)
}

/// The actor's part of the loss from its logits: the clipped surrogate
/// minus `ent_coef` × the entropy, and what it measured.
fn actor_loss(
    logits: &Tensor,
    mb: &Minibatch,
    p: &PpoConfig,
    ent_coef: f64,
) -> (Tensor, ActorPass) {
    let mask = Tensor::ones_like(&mb.old_log_probs);
    let log_p = logits
        .log_softmax(-1, Kind::Float)
        .gather(-1, &mb.actions.unsqueeze(-1), false)
        .squeeze_dim(-1);
    let pg = clipped_surrogate_loss(
        &log_p,
        &mb.old_log_probs,
        &mb.advantages,
        p.clip_range,
        &mask,
    );
    let ent = entropy(logits, &mask);
    let (clip_fraction, approx_kl) =
        clip_fraction_and_kl(&log_p, &mb.old_log_probs, p.clip_range, &mask);
    let pass = ActorPass {
        policy_loss: scalar(&pg),
        entropy: scalar(&ent),
        approx_kl,
        clip_fraction,
        seconds: PassSeconds::default(),
    };
    (pg - ent * ent_coef, pass)
}

/// The actor's pass: forward, its loss, backward.
fn actor_pass(actor: &ActorNetwork, mb: &Minibatch, p: &PpoConfig, ent_coef: f64) -> ActorPass {
    let start = Instant::now();
    let (logits, _) = actor.logits(&mb.obs, &mb.starts, &mb.state.actor, p.sequence);
    let (loss, mut pass) = actor_loss(&logits, mb, p, ent_coef);
    let forward_done = Instant::now();
    loss.backward();
    pass.seconds = PassSeconds {
        forward: (forward_done - start).as_secs_f64(),
        backward: forward_done.elapsed().as_secs_f64(),
    };
    pass
}

/// The critic's pass: forward, `vf_coef` × the value loss, backward.
fn critic_pass(
    critic: &CriticNetwork,
    inputs: &CriticInputs,
    starts: &[bool],
    vf_coef: f64,
    method: SequenceMethod,
) -> CriticPass {
    let start = Instant::now();
    let (values, _) = critic.values(&inputs.obs, starts, &inputs.state, method);
    let vl = value_loss(
        &values,
        &inputs.returns,
        &Tensor::ones_like(&inputs.returns),
    );
    let forward_done = Instant::now();
    (&vl * vf_coef).backward();
    CriticPass {
        value_loss: scalar(&vl),
        seconds: PassSeconds {
            forward: (forward_done - start).as_secs_f64(),
            backward: forward_done.elapsed().as_secs_f64(),
        },
    }
}

/// A shared LSTM's minibatch: one forward over both heads, one backward of
/// the summed loss (timed as the actor's; the critic's pass is its part).
fn shared_pass(
    model: &ActorCritic,
    mb: &Minibatch,
    p: &PpoConfig,
    ent_coef: f64,
) -> (ActorPass, CriticPass) {
    let start = Instant::now();
    let (out, _) = model.forward_with(&mb.obs, &mb.starts, &mb.state, p.sequence);
    let (actor_loss, mut actor) = actor_loss(&out.logits, mb, p, ent_coef);
    let vl = value_loss(&out.values, &mb.returns, &Tensor::ones_like(&mb.returns));
    let forward_done = Instant::now();
    (actor_loss + &vl * p.vf_coef).backward();
    actor.seconds = PassSeconds {
        forward: (forward_done - start).as_secs_f64(),
        backward: forward_done.elapsed().as_secs_f64(),
    };
    let critic = CriticPass {
        value_loss: scalar(&vl),
        seconds: PassSeconds::default(),
    };
    (actor, critic)
}

/// The long-lived thread of the critic's passes, its torch on `threads`
/// threads; `None` (the passes then run one after the other, with a
/// warning) if the system refuses a thread. (The update bench runs its
/// second LSTM pass on one too.)
pub fn critic_thread(threads: i32) -> Option<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "critic-pass".to_string())
        .start_handler(move |_| tch::set_num_threads(threads))
        .build()
        .inspect_err(|e| {
            tracing::warn!(error = %e, "no thread for the critic's passes: the networks' passes run one after the other")
        })
        .ok()
}

/// Runs `actor` on this thread and `critic` on `second` at the same time,
/// or the one after the other without it. A panic in `critic` is re-raised
/// here once both have ended.
pub fn run_both<A, C: Send>(
    second: Option<&rayon::ThreadPool>,
    actor: impl FnOnce() -> A,
    critic: impl FnOnce() -> C + Send,
) -> (A, C) {
    let Some(pool) = second else {
        let a = actor();
        return (a, critic());
    };
    let mut c = None;
    let a = pool.in_place_scope(|s| {
        let slot = &mut c;
        s.spawn(move |_| *slot = Some(critic()));
        actor()
    });
    (a, c.expect("the scope ends after the critic's pass"))
}

/// `windows` states, `init` first, each next one what `step(w, state)`
/// gives from the one before (no autograd): the state at the start of each
/// window of a sequence run window by window.
fn chained<S>(init: S, windows: usize, mut step: impl FnMut(usize, &S) -> S) -> Vec<S> {
    tch::no_grad(|| {
        let mut states = vec![init];
        for w in 0..windows.saturating_sub(1) {
            let next = step(w, &states[w]);
            states.push(next);
        }
        states
    })
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use dialnav_common::agent::rollout::RolloutWorker;
    use dialnav_common::env::input::{InputKind, RunShape};
    use dialnav_common::env::sim::Sim;

    use super::*;

    /// A small learner of `ppo` on `device` seeded `seed`, and a chunk its
    /// current weights collected (`ppo.num_envs` × `ppo.n_steps`).
    fn learner_and_chunk_with(
        ppo: PpoConfig,
        device: Device,
        seed: u64,
    ) -> (Learner, TrajectoryChunk) {
        let sim = Arc::new(Sim::paper());
        let shape = RunShape::new(InputKind::Joint, &sim);
        let policy = PolicyConfig {
            hidden: 16,
            mlp_hidden: 8,
            ..PolicyConfig::default()
        };
        let learner = Learner::new(
            &policy,
            &ppo,
            shape.input_dim,
            shape.num_actions,
            seed,
            device,
        );
        let mut worker = RolloutWorker::new(
            sim,
            InputKind::Joint,
            &policy,
            ppo.num_envs,
            ppo.n_steps,
            seed,
        );
        worker
            .set_weights(learner.version(), &learner.model().to_flat())
            .unwrap();
        let chunk = worker.collect();
        (learner, chunk)
    }

    /// One update of a small learner on `device`, from the same seed and
    /// rollout: the weights after it, and the learner.
    fn one_update(device: Device) -> (Learner, Vec<f32>) {
        let ppo = PpoConfig {
            num_envs: 4,
            n_steps: 16,
            minibatch_size: 32,
            n_epochs: 2,
            // The same precision on every device (`auto` is bf16 on a CPU
            // with bf16 instructions only).
            bf16: crate::train::ppo::Bf16::Off,
            ..PpoConfig::default()
        };
        let (mut learner, chunk) = learner_and_chunk_with(ppo, device, 3);
        let stats = learner.update(&chunk);
        assert!(
            stats.policy_loss.is_finite() && stats.grad_norm > 0.0,
            "{stats:?}"
        );
        let flat = learner.model().to_flat();
        let weights = flat.tensors.into_iter().flat_map(|(_, _, v)| v).collect();
        (learner, weights)
    }

    /// The small update of these tests: 4 environments × 32 steps, two
    /// minibatches of 64, 4 epochs, in f32 — the rollout's precision, so an
    /// on-policy chunk's log-probabilities and values are the learner's to
    /// the last bit, which the identities below need.
    fn small_ppo() -> PpoConfig {
        PpoConfig {
            num_envs: 4,
            n_steps: 32,
            minibatch_size: 64,
            n_epochs: 4,
            bf16: crate::train::ppo::Bf16::Off,
            ..PpoConfig::default()
        }
    }

    /// A small learner with `advantages`, and a chunk its current weights
    /// collected.
    fn learner_and_chunk(advantages: AdvantageEstimator) -> (Learner, TrajectoryChunk) {
        let ppo = PpoConfig {
            advantages: Some(advantages),
            ..small_ppo()
        };
        learner_and_chunk_with(ppo, Device::Cpu, 5)
    }

    fn estimate(learner: &Learner, chunk: &TrajectoryChunk) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let e = estimate_all(learner, chunk);
        (e.advantages, e.targets, e.baseline)
    }

    fn estimate_all(learner: &Learner, chunk: &TrajectoryChunk) -> Estimate {
        let t = ChunkTensors::new(chunk, Device::Cpu);
        learner.estimate(chunk, &t.obs, &t.actions, &t.init)
    }

    /// GAE's advantages and returns of `chunk` at the paper's γ and sb3's λ.
    fn paper_gae(chunk: &TrajectoryChunk) -> (Vec<f32>, Vec<f32>) {
        compute_gae(
            &chunk.rewards,
            &chunk.values,
            &chunk.episode_ends(),
            &chunk.truncation_values,
            &chunk.last_values,
            0.99,
            0.95,
        )
    }

    fn max_gap(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// Truncated BPTT: the segments start from the states the network
    /// reaches there, so their forward gives the whole sequences' outputs
    /// exactly (only the gradients stop at the edges); every step lands in
    /// one segment with its own advantage, and the update takes
    /// `rollout / minibatch_size` steps per epoch over the segments.
    #[test]
    fn bptt_segments_carry_the_state_and_keep_every_step() {
        let ppo = PpoConfig {
            bptt_steps: Some(8),
            minibatch_size: 32,
            ..small_ppo()
        };
        let (mut learner, chunk) = learner_and_chunk_with(ppo, Device::Cpu, 5);
        assert!(
            chunk.episode_starts[4 * 8..].iter().any(|&s| s),
            "episodes start inside the chunk"
        );
        let (whole, _) = learner.prepare_whole(&chunk);
        let (cut, _) = learner.prepare(&chunk);
        assert_eq!((cut.steps, cut.columns), (8, 16));
        let forward = |r: &Rollout| {
            let t = &r.tensors;
            tch::no_grad(|| {
                learner
                    .model()
                    .forward_with(&t.obs, &r.starts, &t.init, SequenceMethod::StepLoop)
                    .0
                    .logits
            })
        };
        // [K, W·B, A] back to [T, B, A].
        let back = forward(&cut)
            .view([8, 4, 4, -1])
            .permute([1, 0, 2, 3])
            .reshape([32, 4, -1]);
        let gap = f64::try_from((back - forward(&whole)).abs().max()).unwrap();
        assert!(gap < 1e-5, "segment outputs differ by {gap}");
        let regroup = |t: &Tensor| t.view([8, 4, 4]).permute([1, 0, 2]).reshape([32, 4]);
        assert!(regroup(&cut.advantages).equal(&whole.advantages));
        assert!(regroup(&cut.tensors.actions).equal(&whole.tensors.actions));
        let stats = learner.update(&chunk);
        assert_eq!((stats.epochs, stats.optimizer_steps), (4, 16));
    }

    /// Without a target every epoch steps every minibatch; a target KL far
    /// below what one step moves the policy stops the update after its
    /// first step (the first minibatch's policy is the rollout's: KL 0).
    #[test]
    fn target_kl_stops_the_epochs_early() {
        let ppo = small_ppo();
        let (mut full, chunk) = learner_and_chunk_with(ppo.clone(), Device::Cpu, 5);
        let stats = full.update(&chunk);
        assert_eq!((stats.epochs, stats.optimizer_steps), (4, 8));
        let limited = PpoConfig {
            target_kl: Some(1e-9),
            ..ppo
        };
        let (mut limited, chunk) = learner_and_chunk_with(limited, Device::Cpu, 5);
        let stats = limited.update(&chunk);
        assert_eq!((stats.epochs, stats.optimizer_steps), (1, 1));
        assert!(
            stats.approx_kl.is_finite() && stats.grad_norm > 0.0,
            "{stats:?}"
        );
    }

    /// On a chunk its own weights collected, V-trace (ρ̄ = c̄ = 1) reads the
    /// rollout's values back from the current critic and gives GAE's value
    /// targets.
    #[test]
    fn vtrace_on_an_on_policy_chunk_gives_gaes_value_targets() {
        let (vtrace, chunk) = learner_and_chunk(AdvantageEstimator::Vtrace);
        let (gae, _) = learner_and_chunk(AdvantageEstimator::Gae);
        let (_, targets, values) = estimate(&vtrace, &chunk);
        let (_, returns, behaviour) = estimate(&gae, &chunk);
        assert_eq!(behaviour, chunk.values);
        assert!(
            max_gap(&values, &chunk.values) < 1e-5,
            "the current critic is the behaviour's"
        );
        assert!(
            max_gap(&targets, &returns) < 1e-4,
            "{}",
            max_gap(&targets, &returns)
        );
    }

    /// After an update, the chunk is an older policy's: V-trace's importance
    /// weights move its targets away from GAE's, and training on it stays
    /// finite.
    #[test]
    fn vtrace_corrects_a_chunk_of_an_older_policy() {
        let (mut learner, chunk) = learner_and_chunk(AdvantageEstimator::Vtrace);
        learner.update(&chunk);
        let (adv, targets, values) = estimate(&learner, &chunk);
        assert!(max_gap(&values, &chunk.values) > 1e-3, "the critic moved");
        let (_, gae_returns) = paper_gae(&chunk);
        assert!(max_gap(&targets, &gae_returns) > 1e-3);
        assert!(adv.iter().chain(&targets).all(|x| x.is_finite()));
        let stats = learner.update(&chunk);
        assert!(
            stats.value_loss.is_finite() && stats.policy_loss.is_finite(),
            "{stats:?}"
        );
    }

    /// The weights of `learner`'s model, flattened.
    fn weights_of(learner: &Learner) -> Vec<f32> {
        let flat = learner.model().to_flat();
        flat.tensors.into_iter().flat_map(|(_, _, v)| v).collect()
    }

    /// On a chunk its own weights collected, π_prox is the behaviour policy:
    /// the decoupled ratio's log-probabilities and advantages are the
    /// behaviour's, and the update lands where PPO's does, with either
    /// estimator.
    #[test]
    fn decoupled_ppo_on_an_on_policy_chunk_is_ppo() {
        for advantages in [AdvantageEstimator::Gae, AdvantageEstimator::Vtrace] {
            let (mut ppo, chunk) = learner_and_chunk(advantages);
            let (mut decoupled, _) = learner_and_chunk(advantages);
            decoupled.ppo.ratio = Some(PpoRatio::Decoupled);
            let (p, d) = (estimate_all(&ppo, &chunk), estimate_all(&decoupled, &chunk));
            assert_eq!(p.ratio_log_probs, chunk.log_probs);
            let gap = max_gap(&d.ratio_log_probs, &chunk.log_probs);
            assert!(gap < 1e-5, "{advantages:?}: log π_prox vs log μ: {gap}");
            let gap = max_gap(&d.advantages, &p.advantages);
            assert!(gap < 1e-4, "{advantages:?}: advantages: {gap}");
            ppo.update(&chunk);
            decoupled.update(&chunk);
            let gap = max_gap(&weights_of(&decoupled), &weights_of(&ppo));
            assert!(gap < 1e-5, "{advantages:?}: max |Δw| = {gap}");
        }
    }

    /// On a chunk one update old, PPO's ratio against the behaviour policy
    /// starts the next update away from 1 and clips from its first step; the
    /// decoupled ratio starts at 1 (one epoch, one minibatch: nothing
    /// clipped, no KL), with GAE's advantages weighted by π_prox / μ.
    #[test]
    fn decoupled_ppo_clips_around_the_policy_at_the_start_of_the_update() {
        let mut stats = Vec::new();
        for ratio in [PpoRatio::Behaviour, PpoRatio::Decoupled] {
            let (mut learner, chunk) = learner_and_chunk(AdvantageEstimator::Gae);
            // Long enough an update that the policy moves past the clip range.
            learner.ppo.n_epochs = 40;
            learner.update(&chunk);
            learner.ppo.ratio = Some(ratio);
            learner.ppo.n_epochs = 1;
            learner.ppo.minibatch_size = chunk.num_envs * chunk.n_steps;
            let e = estimate_all(&learner, &chunk);
            if ratio == PpoRatio::Decoupled {
                assert!(max_gap(&e.ratio_log_probs, &chunk.log_probs) > 1e-3);
                let (gae, _) = paper_gae(&chunk);
                let weighted = proximal_advantages(&gae, &e.ratio_log_probs, &chunk.log_probs, 1.0);
                assert_eq!(e.advantages, weighted);
            }
            stats.push(learner.update(&chunk));
        }
        let (behaviour, decoupled) = (&stats[0], &stats[1]);
        assert!(
            behaviour.clip_fraction > 0.0 && behaviour.approx_kl > 1e-4,
            "{behaviour:?}"
        );
        assert!(
            decoupled.clip_fraction == 0.0 && decoupled.approx_kl.abs() < 1e-6,
            "{decoupled:?}"
        );
    }

    /// The gradients of one minibatch (the whole chunk, one update old so
    /// the ratio is not 1) with the two networks' passes at once on two
    /// threads or one after the other, and the update's statistics.
    fn gradients(parallel: bool) -> (Vec<(String, Tensor)>, UpdateStats) {
        let ppo = PpoConfig {
            num_envs: 4,
            n_steps: 16,
            minibatch_size: 64,
            n_epochs: 2,
            parallel_networks: parallel,
            ..PpoConfig::default()
        };
        let (mut learner, chunk) = learner_and_chunk_with(ppo, Device::Cpu, 7);
        let stats = learner.update(&chunk);
        let (rollout, _) = learner.prepare(&chunk);
        let batch = rollout.minibatch(&[2, 0, 3, 1], true);
        learner.opt.zero_grad();
        learner.backward(&batch);
        let mut grads: Vec<(String, Tensor)> = learner
            .model()
            .var_store()
            .variables()
            .into_iter()
            .map(|(name, v)| (name, v.grad().copy()))
            .collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        (grads, stats)
    }

    #[test]
    fn the_networks_passes_on_two_threads_give_the_sequential_gradients() {
        let (sequential, seq_stats) = gradients(false);
        let (parallel, par_stats) = gradients(true);
        assert_eq!(sequential.len(), parallel.len());
        for ((name, s), (_, p)) in sequential.iter().zip(&parallel) {
            let scale = f64::try_from(s.abs().max()).unwrap();
            assert!(scale > 0.0, "{name}: no gradient");
            let gap = f64::try_from((s - p).abs().max()).unwrap();
            assert!(gap <= 1e-5 * scale, "{name}: max |Δg| {gap} of {scale}");
        }
        for (a, b) in [
            (seq_stats.policy_loss, par_stats.policy_loss),
            (seq_stats.value_loss, par_stats.value_loss),
            (seq_stats.grad_norm, par_stats.grad_norm),
        ] {
            assert!((a - b).abs() <= 1e-5 * a.abs().max(1e-3), "{a} vs {b}");
        }
        let p = par_stats.phases;
        assert!(
            p.actor_forward_seconds > 0.0
                && p.actor_backward_seconds > 0.0
                && p.critic_forward_seconds > 0.0
                && p.critic_backward_seconds > 0.0
                && p.optimizer_seconds > 0.0
                && p.prepare_seconds > 0.0,
            "{p:?}"
        );
    }

    #[test]
    fn the_model_its_moments_and_the_update_live_on_the_learners_device() {
        let (cpu, cpu_weights) = one_update(Device::Cpu);
        let mut devices = vec![(cpu, cpu_weights.clone())];
        if tch::Cuda::is_available() {
            devices.push(one_update(Device::Cuda(0)));
        }
        for (learner, weights) in devices {
            let device = learner.device();
            for (name, v) in learner.model().var_store().variables() {
                assert_eq!(v.device(), device, "{name}");
            }
            for (name, m) in learner.optimizer().state_tensors() {
                assert_eq!(m.device(), device, "{name}");
            }
            // The same seed starts from the same (CPU-drawn) weights on every
            // device, so one update lands close to the CPU's.
            let worst = weights
                .iter()
                .zip(&cpu_weights)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "{device:?}: max |Δw| = {worst}");
        }
    }
}
