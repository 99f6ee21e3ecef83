//! RecurrentPPO's configuration and its pure pieces: `compute_gae`,
//! `compute_vtrace` and `proximal_advantages` (the off-policy corrections for
//! chunks of older policy versions), the clipped surrogate, the value and entropy losses,
//! per-minibatch advantage normalisation. Every loss takes a mask so padding
//! never counts.

use dialnav_common::agent::sequence::SequenceMethod;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// RecurrentPPO's hyperparameters; defaults are the paper's (section VI-B)
/// and sb3-contrib's where the paper is silent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Environments stepped together (the paper: 32).
    pub num_envs: usize,
    /// Steps per environment per rollout (sb3-contrib: 128).
    pub n_steps: usize,
    /// Environment steps per minibatch (the paper: 4096).
    pub minibatch_size: usize,
    /// Passes over each rollout (sb3: 10).
    pub n_epochs: usize,
    /// Discount γ (the paper: 0.99).
    pub gamma: f64,
    /// GAE λ (sb3: 0.95).
    pub gae_lambda: f64,
    /// Adam learning rate α (the paper: 0.002).
    pub learning_rate: f64,
    /// How the learning rate moves over the run (the paper: constant).
    pub lr_schedule: Schedule,
    /// PPO clip range ε (the paper: 0.1).
    pub clip_range: f64,
    /// Weight of the value loss (sb3: 0.5).
    pub vf_coef: f64,
    /// Weight of the entropy bonus (sb3: 0.0).
    pub ent_coef: f64,
    /// How the entropy weight moves over the run (sb3: constant).
    pub ent_schedule: Schedule,
    /// Global gradient-norm clip (sb3: 0.5).
    pub max_grad_norm: f64,
    /// Adam ε (sb3: 1e-5).
    pub adam_eps: f64,
    /// Normalise advantages per minibatch (sb3: true).
    pub normalize_advantage: bool,
    /// Stop an update's epochs early once a minibatch's approximate KL
    /// divergence from the policy PPO's ratio is taken against (`ratio`: the
    /// rollout's, or π_prox) exceeds 1.5 × this, that minibatch's step not
    /// taken (sb3's `target_kl`: unset, no limit).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_kl: Option<f64>,
    /// Truncated back-propagation through time: cut each environment's
    /// `n_steps` into segments of this many steps (it must divide
    /// `n_steps`), each starting from the state the current network reaches
    /// there, so no gradient crosses a segment edge while the state carries
    /// across it; minibatches are then `minibatch_size / bptt_steps`
    /// segments, shuffled. Unset (sb3-contrib): whole sequences.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bptt_steps: Option<usize>,
    /// Torch intra-op threads of the update. Local mode alternates rollouts
    /// and updates, so both cores of a 2-core machine serve the update (2,
    /// the default); use 1 where other processes keep cores busy. With
    /// `parallel_networks` they are split between the two networks' threads
    /// ([`PpoConfig::threads_per_pass`]).
    pub torch_threads: i32,
    /// Run the actor's and the critic's forward and backward passes at the
    /// same time on two threads (separate networks only; with a shared LSTM
    /// the update is one pass; with `torch_threads = 1` one after the
    /// other), each on half of `torch_threads`; gradient clipping and Adam's
    /// step follow, over both. The same gradients as one after the other,
    /// within float rounding. On by default: about as fast as both networks
    /// on two threads when the machine is idle, and slowed far less beside a
    /// busy process, since a one-thread pass has no OpenMP team to stall
    /// (docs/RESULTS.md, "The update beside a busy neighbour").
    pub parallel_networks: bool,
    /// How training runs the LSTM over sequences with episode starts (all
    /// exact). `bucketed` is the default: `chunked` is a little faster in
    /// f32, but the LSTM-256 fast preset learned worse with it
    /// (docs/results/fast/NOTES.md, "Chunks against buckets on the fast
    /// preset").
    pub sequence: SequenceMethod,
    /// Compute the update's forward and backward passes in bfloat16 (the
    /// weights, Adam and the losses stay f32): `true`, `false`, or `"auto"`
    /// ([`Bf16::resolve_with`]), the default: bf16 where the CPU has bf16
    /// instructions (faster there, and it learns as well as f32:
    /// docs/RESULTS.md, "Does bf16 learn as well as f32?"), f32 elsewhere,
    /// where bf16 is emulated and far slower.
    pub bf16: Bf16,
    /// The advantages and value targets of an update: `gae` (GAE over the
    /// behaviour critic's values, as sb3) or `vtrace` (IMPALA's V-trace over
    /// the current critic's values, with truncated importance weights of the
    /// current policy against the behaviour policy; for async mode's
    /// lagging chunks). Unset: by the mode ([`PpoConfig::resolve_for`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub advantages: Option<AdvantageEstimator>,
    /// The policy PPO's ratio is taken against and clipped around:
    /// `behaviour` (π / μ, the policy that collected the chunk: sb3) or
    /// `decoupled` (π / π_prox, π_prox the learner's policy when the update
    /// starts, the advantages those of π_prox: decoupled PPO, Hilton et al.
    /// 2021, APPO's form). The same update on an on-policy chunk. Unset: by
    /// the mode ([`PpoConfig::resolve_for`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ratio: Option<PpoRatio>,
    /// V-trace's ρ̄, the truncation of the importance weights in the
    /// temporal differences and the advantages (IMPALA: 1); with `ratio =
    /// "decoupled"` and GAE, the truncation of π_prox / μ.
    pub vtrace_rho_bar: f64,
    /// V-trace's c̄, the truncation of the trace coefficients (IMPALA: 1).
    pub vtrace_c_bar: f64,
}

/// How an update turns a rollout into advantages and value targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdvantageEstimator {
    /// Generalised advantage estimation on the behaviour values.
    Gae,
    /// V-trace on the current critic's values (off-policy corrected).
    Vtrace,
}

/// Which policy the PPO ratio is taken against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PpoRatio {
    /// π / μ: the behaviour policy that collected the chunk.
    Behaviour,
    /// π / π_prox: the learner's own policy at the start of the update; the
    /// advantages are π_prox's, estimated from μ's samples (V-trace's carry
    /// their truncated weight already, GAE's get it from
    /// [`proximal_advantages`]).
    Decoupled,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_envs: 32,
            n_steps: 128,
            minibatch_size: 4096,
            n_epochs: 10,
            gamma: 0.99,
            gae_lambda: 0.95,
            learning_rate: 0.002,
            lr_schedule: Schedule::Constant,
            clip_range: 0.1,
            vf_coef: 0.5,
            ent_coef: 0.0,
            ent_schedule: Schedule::Constant,
            max_grad_norm: 0.5,
            adam_eps: 1e-5,
            normalize_advantage: true,
            target_kl: None,
            bptt_steps: None,
            torch_threads: 2,
            parallel_networks: true,
            sequence: SequenceMethod::Bucketed,
            bf16: Bf16::Auto,
            advantages: None,
            ratio: None,
            vtrace_rho_bar: 1.0,
            vtrace_c_bar: 1.0,
        }
    }
}

/// Whether an update computes in bfloat16, as `ppo.bf16` spells it: `true`,
/// `false`, or `"auto"`. The run's config keeps the choice, not what it
/// resolved to, since that depends on the machine: a run resumed on
/// another CPU resolves `auto` again there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16 {
    /// bf16 where it is fast: on a CPU with AVX-512 BF16 or AMX BF16
    /// instructions; f32 on any other CPU and on CUDA (not yet measured
    /// on a GPU).
    Auto,
    /// Always bf16 (emulated, and far slower than f32, on a CPU without
    /// bf16 instructions).
    On,
    /// Always f32.
    Off,
}

impl From<bool> for Bf16 {
    fn from(on: bool) -> Bf16 {
        if on { Bf16::On } else { Bf16::Off }
    }
}

impl Bf16 {
    /// Whether an update on `device` computes in bf16, `cpu_has_bf16`
    /// saying whether this CPU has bf16 instructions
    /// ([`crate::train::device::this_cpu_has_bf16`]) — asked only for `auto` on
    /// the CPU.
    pub fn resolve_with(self, device: tch::Device, cpu_has_bf16: impl FnOnce() -> bool) -> bool {
        match self {
            Bf16::On => true,
            Bf16::Off => false,
            Bf16::Auto => device == tch::Device::Cpu && cpu_has_bf16(),
        }
    }
}

/// How logs, benchmarks and `learner info` name an update's resolved
/// precision: `bf16` or `f32`.
pub fn precision_name(bf16: bool) -> &'static str {
    if bf16 { "bf16" } else { "f32" }
}

impl Serialize for Bf16 {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Bf16::Auto => s.serialize_str("auto"),
            Bf16::On => s.serialize_bool(true),
            Bf16::Off => s.serialize_bool(false),
        }
    }
}

impl<'de> Deserialize<'de> for Bf16 {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Bf16, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = Bf16;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(r#"true, false or "auto""#)
            }
            fn visit_bool<E: serde::de::Error>(self, on: bool) -> Result<Bf16, E> {
                Ok(Bf16::from(on))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Bf16, E> {
                match v {
                    "auto" => Ok(Bf16::Auto),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(Visitor)
    }
}

/// How a coefficient (the learning rate, the entropy weight) moves over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// The configured value throughout (the paper, sb3's default).
    Constant,
    /// From the configured value at the first update down to 0 at
    /// `train.total_steps` (CleanRL's `anneal_lr`).
    Linear,
}

/// The value of a coefficient configured as `base` for the update that
/// starts at `env_steps` of `total`.
pub fn scheduled_value(base: f64, schedule: Schedule, env_steps: u64, total: u64) -> f64 {
    match schedule {
        Schedule::Constant => base,
        Schedule::Linear => {
            let left = 1.0 - env_steps as f64 / total.max(1) as f64;
            base * left.clamp(0.0, 1.0)
        }
    }
}

/// Why a PPO config was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("ppo config: field `{field}`: {message}")]
pub struct PpoConfigError {
    /// The field.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

/// Whether a run's chunks can lag the policy being trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Chunks {
    /// Every chunk is of the current policy (local mode, sync mode).
    OnPolicy,
    /// Chunks may be older versions' (async mode).
    Lagging,
}

impl PpoConfig {
    /// Whether the update runs the two networks' passes at once:
    /// `parallel_networks` with at least two torch threads to split (with
    /// one, the passes run one after the other on it).
    pub fn networks_in_parallel(&self) -> bool {
        self.parallel_networks && self.torch_threads >= 2
    }

    /// Torch threads of each pass of the update: all of `torch_threads`, or
    /// half of them when the two networks run at once.
    pub fn threads_per_pass(&self) -> i32 {
        if self.networks_in_parallel() {
            self.torch_threads / 2
        } else {
            self.torch_threads
        }
    }

    /// Sets what the config leaves unset by how the run's chunks come: on
    /// policy, GAE with the behaviour ratio (sb3's PPO, the paper's); lagging,
    /// V-trace with the decoupled ratio — the pair that learned in async mode
    /// where the others did not (docs/RESULTS.md, "Async mode: the
    /// off-policy correction"). Runs write their config resolved, so a
    /// resumed run keeps what it started with.
    pub fn resolve_for(&mut self, chunks: Chunks) {
        let (advantages, ratio) = match chunks {
            Chunks::OnPolicy => (AdvantageEstimator::Gae, PpoRatio::Behaviour),
            Chunks::Lagging => (AdvantageEstimator::Vtrace, PpoRatio::Decoupled),
        };
        self.advantages.get_or_insert(advantages);
        self.ratio.get_or_insert(ratio);
    }

    /// The advantage estimator (an unresolved config's: on policy's).
    pub fn estimator(&self) -> AdvantageEstimator {
        self.advantages.unwrap_or(AdvantageEstimator::Gae)
    }

    /// The ratio (an unresolved config's: on policy's).
    pub fn ppo_ratio(&self) -> PpoRatio {
        self.ratio.unwrap_or(PpoRatio::Behaviour)
    }

    /// Checks every field; the minibatch must hold whole environment
    /// sequences (a multiple of `n_steps`) that divide the rollout.
    pub fn validate(&self) -> Result<(), PpoConfigError> {
        let err = |field, message: String| Err(PpoConfigError { field, message });
        for (field, v) in [
            ("num_envs", self.num_envs),
            ("n_steps", self.n_steps),
            ("n_epochs", self.n_epochs),
        ] {
            if v == 0 {
                return err(field, "must be at least 1".into());
            }
        }
        if let Some(k) = self.bptt_steps
            && (k == 0 || !self.n_steps.is_multiple_of(k))
        {
            return err(
                "bptt_steps",
                format!(
                    "{k} must divide n_steps ({}) and be at least 1",
                    self.n_steps
                ),
            );
        }
        let rollout = self.num_envs * self.n_steps;
        let (sequence, name) = match self.bptt_steps {
            Some(k) => (k, "bptt_steps"),
            None => (self.n_steps, "n_steps"),
        };
        if self.minibatch_size == 0
            || !self.minibatch_size.is_multiple_of(sequence)
            || !rollout.is_multiple_of(self.minibatch_size)
        {
            return err(
                "minibatch_size",
                format!(
                    "{} must be a multiple of {name} ({sequence}) that divides num_envs × n_steps ({rollout})",
                    self.minibatch_size
                ),
            );
        }
        for (field, v, lo, hi) in [
            ("gamma", self.gamma, 0.0, 1.0),
            ("gae_lambda", self.gae_lambda, 0.0, 1.0),
            ("clip_range", self.clip_range, 0.0, 10.0),
            ("vf_coef", self.vf_coef, 0.0, 1e6),
            ("ent_coef", self.ent_coef, 0.0, 1e6),
        ] {
            if !(lo..=hi).contains(&v) {
                return err(field, format!("{v} is not in [{lo}, {hi}]"));
            }
        }
        for (field, v) in [
            ("learning_rate", self.learning_rate),
            ("max_grad_norm", self.max_grad_norm),
            ("adam_eps", self.adam_eps),
            ("vtrace_rho_bar", self.vtrace_rho_bar),
            ("vtrace_c_bar", self.vtrace_c_bar),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return err(field, format!("{v} must be positive and finite"));
            }
        }
        if let Some(kl) = self.target_kl
            && !(kl > 0.0 && kl.is_finite())
        {
            return err("target_kl", format!("{kl} must be positive and finite"));
        }
        if !(1..=256).contains(&self.torch_threads) {
            return err(
                "torch_threads",
                format!("{} is not in 1..=256", self.torch_threads),
            );
        }
        Ok(())
    }
}

/// T of a `[T, B]` rollout of `n` steps whose other arrays have `lens`;
/// panics (a caller's bug) when the shapes disagree.
fn rollout_steps(b: usize, n: usize, lens: &[usize]) -> usize {
    assert!(
        b > 0 && n.is_multiple_of(b),
        "rollout of {n} steps is not [T, {b}]"
    );
    assert!(lens.iter().all(|&l| l == n), "arrays of {lens:?}, not {n}");
    n / b
}

/// Generalised advantage estimation over a rollout stored time-major,
/// `[T, B]` row-major (index `t * B + b`).
///
/// - `episode_ends[t, b]`: the episode ended on step t (terminated or
///   truncated), so nothing is bootstrapped across it;
/// - `truncation_values[t, b]`: the critic's value of the last observation
///   of an episode truncated on step t (0 elsewhere): a truncated episode
///   bootstraps from it, a terminated one from 0;
/// - `last_values[b]`: the value of the observation after the rollout.
///
/// Returns `(advantages, returns)`, both `[T, B]`, with
/// `δ_t = r_t + γ V_next − V_t` and `A_t = δ_t + γλ A_{t+1}` within an episode.
pub fn compute_gae(
    rewards: &[f32],
    values: &[f32],
    episode_ends: &[bool],
    truncation_values: &[f32],
    last_values: &[f32],
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let (b, n) = (last_values.len(), rewards.len());
    let t_len = rollout_steps(
        b,
        n,
        &[values.len(), episode_ends.len(), truncation_values.len()],
    );
    let mut advantages = vec![0.0f32; n];
    for (env, &last_value) in last_values.iter().enumerate() {
        let mut next_advantage = 0.0f32;
        for t in (0..t_len).rev() {
            let i = t * b + env;
            let (next_value, carry) = if episode_ends[i] {
                (truncation_values[i], 0.0)
            } else if t + 1 < t_len {
                (values[i + b], next_advantage)
            } else {
                (last_value, next_advantage)
            };
            let delta = rewards[i] + gamma * next_value - values[i];
            next_advantage = delta + gamma * lambda * carry;
            advantages[i] = next_advantage;
        }
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

/// V-trace (Espeholt et al. 2018, IMPALA) over a rollout stored as
/// [`compute_gae`]'s, for chunks collected by an older policy: `log_rhos[t,
/// b]` is log π(a_t | x_t) − log μ(a_t | x_t), the current policy against
/// the behaviour policy. With ρ_t = min(ρ̄, e^{log ρ_t}) and
/// c_t = λ min(c̄, e^{log ρ_t}):
///
/// - `δ_t = ρ_t (r_t + γ V_next − V_t)`,
/// - `v_t = V_t + δ_t + γ c_t (v_{t+1} − V_{t+1})` within an episode (the
///   value targets), bootstrapped like GAE at episode ends and after the
///   rollout,
/// - `A_t = ρ_t (r_t + γ v_{t+1} − V_t)` (the policy-gradient advantages).
///
/// Returns `(advantages, value_targets)`. On-policy (`log_rhos` 0 and
/// ρ̄ = c̄ = 1) the value targets are GAE's returns for the same λ. The
/// update uses it with `advantages = "vtrace"`.
#[allow(clippy::too_many_arguments)]
pub fn compute_vtrace(
    rewards: &[f32],
    values: &[f32],
    episode_ends: &[bool],
    truncation_values: &[f32],
    last_values: &[f32],
    log_rhos: &[f32],
    gamma: f32,
    lambda: f32,
    rho_bar: f32,
    c_bar: f32,
) -> (Vec<f32>, Vec<f32>) {
    let (b, n) = (last_values.len(), rewards.len());
    let t_len = rollout_steps(
        b,
        n,
        &[
            values.len(),
            episode_ends.len(),
            truncation_values.len(),
            log_rhos.len(),
        ],
    );
    let mut advantages = vec![0.0f32; n];
    let mut targets = vec![0.0f32; n];
    for (env, &last_value) in last_values.iter().enumerate() {
        // v_{t+1} − V_{t+1} and v_{t+1} of the step after t.
        let (mut next_correction, mut next_target) = (0.0f32, last_value);
        for t in (0..t_len).rev() {
            let i = t * b + env;
            let (next_value, next_target_here, carry) = if episode_ends[i] {
                (truncation_values[i], truncation_values[i], 0.0)
            } else if t + 1 < t_len {
                (values[i + b], next_target, next_correction)
            } else {
                (last_value, last_value, 0.0)
            };
            let ratio = log_rhos[i].exp();
            let rho = ratio.min(rho_bar);
            let c = lambda * ratio.min(c_bar);
            let delta = rho * (rewards[i] + gamma * next_value - values[i]);
            next_correction = delta + gamma * c * carry;
            targets[i] = values[i] + next_correction;
            advantages[i] = rho * (rewards[i] + gamma * next_target_here - values[i]);
            next_target = targets[i];
        }
    }
    (advantages, targets)
}

/// Decoupled PPO's advantages from GAE's: `A_t` of the behaviour policy μ's
/// sample weighted by the truncated importance weight of the proximal policy,
/// `min(ρ̄, π_prox(a_t | x_t) / μ(a_t | x_t))`, as V-trace weights its own
/// (`ρ_t`). `log_prox` and `log_behaviour` are the two log-probabilities of
/// the chunk's actions. With π_prox = μ (an on-policy chunk, ρ̄ ≥ 1) the
/// advantages come back unchanged.
pub fn proximal_advantages(
    advantages: &[f32],
    log_prox: &[f32],
    log_behaviour: &[f32],
    rho_bar: f32,
) -> Vec<f32> {
    assert!(
        advantages.len() == log_prox.len() && log_prox.len() == log_behaviour.len(),
        "arrays of {}, {} and {}",
        advantages.len(),
        log_prox.len(),
        log_behaviour.len()
    );
    advantages
        .iter()
        .zip(log_prox.iter().zip(log_behaviour))
        .map(|(a, (p, b))| a * (p - b).exp().min(rho_bar))
        .collect()
}

/// The mean of `x` over the positions where `mask` is 1.
pub fn masked_mean(x: &Tensor, mask: &Tensor) -> Tensor {
    (x * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}

/// Advantages normalised to zero mean and unit standard deviation over the
/// masked positions (sb3: unbiased std, + 1e-8).
pub fn normalize_advantages(adv: &Tensor, mask: &Tensor) -> Tensor {
    let n = mask.sum(Kind::Float);
    let mean = masked_mean(adv, mask);
    let var = (((adv - &mean) * mask).square().sum(Kind::Float) / (n - 1.0).clamp_min(1.0))
        .clamp_min(0.0);
    (adv - mean) / (var.sqrt() + 1e-8)
}

/// PPO's clipped surrogate loss, `−E[min(ρA, clip(ρ, 1−ε, 1+ε)A)]` with
/// `ρ = exp(log π − log π_old)`, over the masked positions.
pub fn clipped_surrogate_loss(
    log_prob: &Tensor,
    old_log_prob: &Tensor,
    adv: &Tensor,
    clip: f64,
    mask: &Tensor,
) -> Tensor {
    let ratio = (log_prob - old_log_prob).exp();
    let unclipped = &ratio * adv;
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * adv;
    -masked_mean(&unclipped.minimum(&clipped), mask)
}

/// The value loss, the mean squared error to the returns (sb3: no ½, no
/// clipping).
pub fn value_loss(values: &Tensor, returns: &Tensor, mask: &Tensor) -> Tensor {
    masked_mean(&(values - returns).square(), mask)
}

/// The mean entropy of the categorical distributions given by `logits
/// [.., A]`, over the masked positions.
pub fn entropy(logits: &Tensor, mask: &Tensor) -> Tensor {
    let log_p = logits.log_softmax(-1, Kind::Float);
    let h = -(log_p.exp() * &log_p).sum_dim_intlist(-1, false, Kind::Float);
    masked_mean(&h, mask)
}

/// The fraction of masked positions whose ratio left `[1−ε, 1+ε]`, and the
/// approximate KL `E[(ρ − 1) − log ρ]` (both for logging).
pub fn clip_fraction_and_kl(
    log_prob: &Tensor,
    old_log_prob: &Tensor,
    clip: f64,
    mask: &Tensor,
) -> (f64, f64) {
    tch::no_grad(|| {
        let log_ratio = log_prob - old_log_prob;
        let ratio = log_ratio.exp();
        let clipped = (&ratio - 1.0).abs().gt(clip).to_kind(Kind::Float);
        let kl = (&ratio - 1.0) - log_ratio;
        (
            f64::try_from(masked_mean(&clipped, mask)).unwrap_or(f64::NAN),
            f64::try_from(masked_mean(&kl, mask)).unwrap_or(f64::NAN),
        )
    })
}

/// Whether a minibatch's approximate KL divergence `approx_kl` from the
/// rollout's policy ends the update's epochs: above 1.5 × `target_kl`, as
/// sb3's PPO; never without a target.
pub fn exceeds_target_kl(approx_kl: f64, target_kl: Option<f64>) -> bool {
    target_kl.is_some_and(|target| approx_kl > 1.5 * target)
}

/// Explained variance `1 − Var[returns − values] / Var[returns]` (NaN when
/// the returns do not vary).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let n = values.len() as f64;
    let var = |xs: &[f64]| {
        let m = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let r: Vec<f64> = returns.iter().map(|&x| f64::from(x)).collect();
    let diff: Vec<f64> = returns
        .iter()
        .zip(values)
        .map(|(&r, &v)| f64::from(r - v))
        .collect();
    let vr = var(&r);
    if vr == 0.0 {
        f64::NAN
    } else {
        1.0 - var(&diff) / vr
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parallel_networks_split_the_torch_threads_between_them() {
        let threads = |torch_threads, parallel_networks| {
            PpoConfig {
                torch_threads,
                parallel_networks,
                ..PpoConfig::default()
            }
            .threads_per_pass()
        };
        assert_eq!(threads(2, false), 2);
        assert_eq!(threads(2, true), 1);
        assert_eq!(threads(1, true), 1);
        assert_eq!(threads(8, true), 4);
        assert_eq!(threads(3, true), 1);
        // One torch thread: one pass after the other, on it.
        let one = PpoConfig {
            torch_threads: 1,
            ..PpoConfig::default()
        };
        assert!(PpoConfig::default().networks_in_parallel());
        assert!(!one.networks_in_parallel());
        let parsed: PpoConfig = toml::from_str("parallel_networks = true").unwrap();
        assert!(parsed.parallel_networks);
    }

    #[test]
    fn bf16_is_true_false_or_auto_and_auto_follows_the_cpu() {
        let parse = |text: &str| toml::from_str::<PpoConfig>(text).map(|c| c.bf16);
        // The default: bf16 where it is fast, f32 elsewhere.
        assert_eq!(parse("").unwrap(), Bf16::Auto);
        assert_eq!(parse("bf16 = true").unwrap(), Bf16::On);
        assert_eq!(parse("bf16 = false").unwrap(), Bf16::Off);
        assert_eq!(parse("bf16 = \"auto\"").unwrap(), Bf16::Auto);
        for bad in ["bf16 = \"yes\"", "bf16 = 1"] {
            let e = parse(bad).unwrap_err().to_string();
            assert!(e.contains("bf16") && e.contains("\"auto\""), "{bad}: {e}");
        }
        // What a run directory's config.toml holds reads back the same.
        for choice in [Bf16::On, Bf16::Off, Bf16::Auto] {
            let c = PpoConfig {
                bf16: choice,
                ..PpoConfig::default()
            };
            let text = toml::to_string(&c).unwrap();
            assert_eq!(toml::from_str::<PpoConfig>(&text).unwrap(), c, "{text}");
        }
        let cuda = tch::Device::Cuda(0);
        let cpu = tch::Device::Cpu;
        assert!(Bf16::Auto.resolve_with(cpu, || true));
        assert!(!Bf16::Auto.resolve_with(cpu, || false));
        // The CPU is asked about only where the answer matters.
        let unasked = || -> bool { panic!("the CPU's bf16 support was read") };
        assert!(!Bf16::Auto.resolve_with(cuda, unasked));
        assert!(Bf16::On.resolve_with(cpu, unasked));
        assert!(Bf16::On.resolve_with(cuda, unasked));
        assert!(!Bf16::Off.resolve_with(cpu, unasked));
    }

    #[test]
    fn linear_schedule_anneals_to_zero_at_the_total() {
        let lr = |steps| scheduled_value(0.002, Schedule::Linear, steps, 1000);
        assert_eq!(lr(0), 0.002);
        assert!((lr(250) - 0.0015).abs() < 1e-12);
        assert_eq!(lr(1000), 0.0);
        assert_eq!(lr(2000), 0.0, "a run extended past its total stays at 0");
        assert_eq!(scheduled_value(0.002, Schedule::Constant, 900, 1000), 0.002);
    }

    fn t(xs: &[f32]) -> Tensor {
        Tensor::from_slice(xs)
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-5
    }

    fn assert_close(got: &[f32], want: &[f32]) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!(close(f64::from(*g), f64::from(*w)), "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn paper_defaults_validate() {
        let c = PpoConfig::default();
        c.validate().unwrap();
        assert_eq!(
            (c.num_envs, c.minibatch_size, c.learning_rate, c.clip_range),
            (32, 4096, 0.002, 0.1)
        );
        let bad = PpoConfig {
            minibatch_size: 1000,
            ..PpoConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "minibatch_size");
        let bad = PpoConfig {
            learning_rate: 0.0,
            ..PpoConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "learning_rate");
        let bad = PpoConfig {
            vtrace_c_bar: 0.0,
            ..PpoConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "vtrace_c_bar");
        for kl in [0.0, -0.01, f64::NAN] {
            let bad = PpoConfig {
                target_kl: Some(kl),
                ..PpoConfig::default()
            };
            assert_eq!(bad.validate().unwrap_err().field, "target_kl");
        }
        assert_eq!((c.advantages, c.ratio, c.target_kl), (None, None, None));
        assert_eq!(c.bptt_steps, None);
        let v: PpoConfig = toml::from_str("advantages = \"vtrace\"").unwrap();
        assert_eq!(v.advantages, Some(AdvantageEstimator::Vtrace));
        let e = toml::from_str::<PpoConfig>("advantages = \"retrace\"").unwrap_err();
        assert!(e.to_string().contains("retrace"), "{e}");
        let d: PpoConfig = toml::from_str("ratio = \"decoupled\"").unwrap();
        assert_eq!(d.ratio, Some(PpoRatio::Decoupled));
        let e = toml::from_str::<PpoConfig>("ratio = \"proximal\"").unwrap_err();
        assert!(e.to_string().contains("proximal"), "{e}");
    }

    #[test]
    fn bptt_segments_divide_the_rollout_and_size_the_minibatches() {
        let with = |bptt_steps, minibatch_size| PpoConfig {
            num_envs: 8,
            n_steps: 128,
            bptt_steps,
            minibatch_size,
            ..PpoConfig::default()
        };
        with(Some(32), 256).validate().unwrap();
        with(Some(128), 1024).validate().unwrap();
        for k in [0, 3, 256] {
            let e = with(Some(k), 1024).validate().unwrap_err();
            assert_eq!(e.field, "bptt_steps", "{k}");
        }
        // Minibatches are whole segments: 64 steps are two segments of 32,
        // half a sequence of 128; 192 steps do not divide the rollout.
        with(Some(32), 64).validate().unwrap();
        with(Some(32), 192).validate().unwrap_err();
        let e = with(None, 64).validate().unwrap_err();
        assert!(e.message.contains("n_steps (128)"), "{}", e.message);
        let e = with(Some(32), 48).validate().unwrap_err();
        assert!(e.message.contains("bptt_steps (32)"), "{}", e.message);
        // Unset is not written, so the paper's configs read as before.
        let text = toml::to_string(&PpoConfig::default()).unwrap();
        assert!(!text.contains("bptt_steps"), "{text}");
        let set: PpoConfig = toml::from_str("bptt_steps = 16").unwrap();
        assert_eq!(set.bptt_steps, Some(16));
    }

    #[test]
    fn unset_corrections_follow_the_mode_and_set_ones_stay() {
        let resolved = |mut c: PpoConfig, chunks| {
            c.resolve_for(chunks);
            (
                c.estimator(),
                c.ppo_ratio(),
                c.advantages.is_some() && c.ratio.is_some(),
            )
        };
        let unset = PpoConfig::default();
        assert_eq!(
            (unset.estimator(), unset.ppo_ratio()),
            (AdvantageEstimator::Gae, PpoRatio::Behaviour)
        );
        assert_eq!(
            resolved(unset.clone(), Chunks::OnPolicy),
            (AdvantageEstimator::Gae, PpoRatio::Behaviour, true)
        );
        assert_eq!(
            resolved(unset, Chunks::Lagging),
            (AdvantageEstimator::Vtrace, PpoRatio::Decoupled, true)
        );
        let set = PpoConfig {
            advantages: Some(AdvantageEstimator::Gae),
            ..PpoConfig::default()
        };
        assert_eq!(
            resolved(set, Chunks::Lagging),
            (AdvantageEstimator::Gae, PpoRatio::Decoupled, true)
        );
        // A resolved config is written out whole, and reads back the same.
        let mut c = PpoConfig::default();
        c.resolve_for(Chunks::Lagging);
        let text = toml::to_string(&c).unwrap();
        assert!(
            text.contains("advantages = \"vtrace\"") && text.contains("ratio = \"decoupled\""),
            "{text}"
        );
        assert_eq!(toml::from_str::<PpoConfig>(&text).unwrap(), c);
    }

    /// A = [2, −1, 4]; π_prox / μ = [1.5, 0.5, 1]; ρ̄ = 1 truncates the
    /// first weight to 1: [2, −0.5, 4]; ρ̄ = 2 leaves it: [3, −0.5, 4].
    #[test]
    fn proximal_advantages_by_hand() {
        let adv = [2.0, -1.0, 4.0];
        let prox = [1.5f32.ln(), 0.5f32.ln(), -0.7];
        let behaviour = [0.0, 0.0, -0.7];
        assert_close(
            &proximal_advantages(&adv, &prox, &behaviour, 1.0),
            &[2.0, -0.5, 4.0],
        );
        assert_close(
            &proximal_advantages(&adv, &prox, &behaviour, 2.0),
            &[3.0, -0.5, 4.0],
        );
        assert_eq!(proximal_advantages(&adv, &behaviour, &behaviour, 1.0), adv);
    }

    #[test]
    fn gae_by_hand_one_env() {
        // T = 3, B = 1, γ = 0.5, λ = 0.5, no episode end, last value 4.
        // δ2 = 3 + 0.5·4 − 3 = 2;  A2 = 2
        // δ1 = 2 + 0.5·3 − 2 = 1.5; A1 = 1.5 + 0.25·2 = 2
        // δ0 = 1 + 0.5·2 − 1 = 1;   A0 = 1 + 0.25·2 = 1.5
        let (adv, ret) = compute_gae(
            &[1., 2., 3.],
            &[1., 2., 3.],
            &[false; 3],
            &[0.; 3],
            &[4.],
            0.5,
            0.5,
        );
        assert_eq!(adv, vec![1.5, 2.0, 2.0]);
        assert_eq!(ret, vec![2.5, 4.0, 5.0]);
    }

    #[test]
    fn gae_stops_at_terminations_and_bootstraps_truncations() {
        // Terminated at t = 1: δ1 = 2 − 2 = 0 (no bootstrap), A0 does not see past it.
        let (adv, _) = compute_gae(
            &[1., 2., 3.],
            &[1., 2., 3.],
            &[false, true, false],
            &[0.; 3],
            &[4.],
            0.5,
            0.5,
        );
        // δ2 = 3 + 2 − 3 = 2; δ1 = 0; δ0 = 1 + 0.5·2 − 1 = 1, A0 = 1 + 0.25·0 = 1.
        assert_eq!(adv, vec![1.0, 0.0, 2.0]);
        // Truncated at t = 1 with V(final obs) = 6: δ1 = 2 + 3 − 2 = 3.
        let (adv, _) = compute_gae(
            &[1., 2., 3.],
            &[1., 2., 3.],
            &[false, true, false],
            &[0., 6., 0.],
            &[4.],
            0.5,
            0.5,
        );
        assert_eq!(adv, vec![1.0 + 0.25 * 3.0, 3.0, 2.0]);
    }

    /// T = 2, one env, γ = 0.5, r = [1, 2], V = [0.5, 1], V after = 2, λ = 1.
    /// On-policy: v_1 = 1 + (2 + 0.5·2 − 1) = 3, and v_0 = 0.5 plus
    /// (1 + 0.5·1 − 0.5) plus 0.5·(3 − 1), which is 2.5 (= 1 + 0.5·2 +
    /// 0.25·2); A_0 = 1 + 0.5·3 − 0.5 = 2,
    /// A_1 = 2 + 0.5·2 − 1 = 2. Off-policy, ρ = [2 → 1, 0.5]: δ_1 = 0.5·2 = 1,
    /// v_1 = 2; δ_0 = 1, v_0 = 0.5 + 1 + 0.5·1·(2 − 1) = 2; A_0 = 1 + 0.5·2 −
    /// 0.5 = 1.5, A_1 = 0.5·(2 + 1 − 1) = 1.
    #[test]
    fn vtrace_by_hand_one_env() {
        let run = |log_rhos: &[f32]| {
            compute_vtrace(
                &[1.0, 2.0],
                &[0.5, 1.0],
                &[false, false],
                &[0.0, 0.0],
                &[2.0],
                log_rhos,
                0.5,
                1.0,
                1.0,
                1.0,
            )
        };
        let (adv, targets) = run(&[0.0, 0.0]);
        assert_close(&targets, &[2.5, 3.0]);
        assert_close(&adv, &[2.0, 2.0]);
        let (adv, targets) = run(&[2f32.ln(), 0.5f32.ln()]);
        assert_close(&targets, &[2.0, 2.0]);
        assert_close(&adv, &[1.5, 1.0]);
    }

    #[test]
    fn vtrace_on_policy_targets_are_gae_returns() {
        // T = 4, B = 2, a termination in env 0 at t = 1, a truncation in env 1
        // at t = 2.
        let rewards = [0.1, -0.2, 1.0, 0.3, -0.5, 0.7, 0.2, 0.4];
        let values = [0.3, 0.1, -0.4, 0.6, 0.2, 0.5, 0.9, -0.1];
        let mut ends = [false; 8];
        ends[2] = true; // t = 1, env 0
        ends[5] = true; // t = 2, env 1
        let mut truncation_values = [0.0; 8];
        truncation_values[5] = 0.8;
        let last = [0.25, -0.35];
        for lambda in [1.0, 0.95, 0.5] {
            let (_, returns) = compute_gae(
                &rewards,
                &values,
                &ends,
                &truncation_values,
                &last,
                0.9,
                lambda,
            );
            let (_, targets) = compute_vtrace(
                &rewards,
                &values,
                &ends,
                &truncation_values,
                &last,
                &[0.0; 8],
                0.9,
                lambda,
                1.0,
                1.0,
            );
            assert_close(&targets, &returns);
        }
    }

    #[test]
    fn gae_keeps_environments_apart() {
        // B = 2 interleaved time-major: env 0 rewards 1,1; env 1 rewards 0,0.
        let (adv, _) = compute_gae(
            &[1., 0., 1., 0.],
            &[0.; 4],
            &[false; 4],
            &[0.; 4],
            &[0., 10.],
            1.0,
            1.0,
        );
        assert_eq!(adv, vec![2.0, 10.0, 1.0, 10.0]);
    }

    #[test]
    fn clipped_surrogate_by_hand() {
        // ρ = e^{ln 1.5} = 1.5 with A = 2: min(3, 1.1·2) = 2.2
        // ρ = 0.5 with A = −1: min(−0.5, 0.9·−1) = −0.9
        // masked third position ignored.  Loss = −(2.2 − 0.9)/2 = −0.65.
        let lp = t(&[1.5f32.ln(), 0.5f32.ln(), 9.0]);
        let old = t(&[0., 0., 0.]);
        let loss = clipped_surrogate_loss(&lp, &old, &t(&[2., -1., 5.]), 0.1, &t(&[1., 1., 0.]));
        assert!(close(f64::try_from(loss).unwrap(), -0.65));
        let (frac, kl) = clip_fraction_and_kl(&lp, &old, 0.1, &t(&[1., 1., 0.]));
        assert!(close(frac, 1.0));
        // KL terms: (0.5 − ln 1.5) and (−0.5 − ln 0.5).
        let expect = ((0.5 - 1.5f64.ln()) + (-0.5 - 0.5f64.ln())) / 2.0;
        assert!(close(kl, expect), "{kl} vs {expect}");
    }

    #[test]
    fn value_and_entropy_losses_by_hand() {
        let v = value_loss(&t(&[1., 2., 7.]), &t(&[2., 4., 0.]), &t(&[1., 1., 0.]));
        assert!(close(f64::try_from(v).unwrap(), (1.0 + 4.0) / 2.0));
        // Uniform over 4 actions: entropy ln 4; a one-hot-ish row: ~0.
        let logits = Tensor::from_slice(&[0f32, 0., 0., 0., 100., 0., 0., 0.]).view([2, 4]);
        let h = entropy(&logits, &t(&[1., 0.]));
        assert!(close(f64::try_from(h).unwrap(), 4f64.ln()));
        let h = entropy(&logits, &t(&[0., 1.]));
        assert!(f64::try_from(h).unwrap() < 1e-6);
    }

    #[test]
    fn advantage_normalisation_ignores_padding() {
        let adv = t(&[1., 3., 100.]);
        let n = normalize_advantages(&adv, &t(&[1., 1., 0.]));
        // mean 2, unbiased std √2.
        let v: Vec<f32> = Vec::try_from(n).unwrap();
        assert!(
            close(f64::from(v[0]), -1.0 / 2f64.sqrt()) && close(f64::from(v[1]), 1.0 / 2f64.sqrt())
        );
    }

    #[test]
    fn target_kl_stops_above_one_and_a_half_times_the_target() {
        assert!(!exceeds_target_kl(0.03, Some(0.02)));
        assert!(exceeds_target_kl(0.0301, Some(0.02)));
        assert!(!exceeds_target_kl(1e9, None));
    }

    #[test]
    fn explained_variance_by_hand() {
        assert!(close(explained_variance(&[1., 2., 3.], &[1., 2., 3.]), 1.0));
        assert!(close(explained_variance(&[0., 0., 0.], &[1., 2., 3.]), 0.0));
        assert!(explained_variance(&[1., 2.], &[5., 5.]).is_nan());
    }
}
