//! Learned policies outside training: loading one from a checkpoint (its own
//! config and domain) and evaluating one with the arg-max policy on an
//! evaluation set — the one evaluation that training, `eval` and
//! `baselines` share.

use std::path::Path;
use std::sync::Arc;

use dialnav_common::agent::model_agent::ModelAgent;
use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::env::domain::Domain;
use dialnav_common::env::eval::evaluate;
use dialnav_common::env::input::RunShape;
use dialnav_common::env::sim::{EpisodeStats, Sim};
use dialnav_common::env::stats::EvalReport;
use tch::Device;

use crate::policies::Method;
use crate::run::checkpoint::Checkpoint;
use crate::run::error::LearnerError;
use crate::train::config::RunConfig;

/// The evaluation set learned policies are evaluated on during training.
pub const TRAINING_EVAL_SET: u64 = 0;

/// Evaluates `model` with the arg-max policy on `episodes` episodes of the
/// evaluation set `eval_set`.
pub fn evaluate_model(
    sim: &Sim,
    method: Method,
    model: ActorCritic,
    episodes: usize,
    eval_set: u64,
    name: &str,
) -> EvalReport {
    EvalReport::from_episodes(
        name,
        &model_episodes(sim, method, model, episodes, eval_set),
    )
}

/// The episodes [`evaluate_model`] summarizes, one by one.
pub fn model_episodes(
    sim: &Sim,
    method: Method,
    model: ActorCritic,
    episodes: usize,
    eval_set: u64,
) -> Vec<EpisodeStats> {
    let mut agent = ModelAgent::new(model, sim, method.input_kind(), true);
    evaluate(sim, &mut agent, episodes, eval_set)
}

/// Loads a learned policy from a checkpoint directory (its own config and
/// domain), for `eval`, `baselines` and `transcript`, with the simulator its
/// run evaluated on (`RunConfig::eval_env`: the held-out houses of a run
/// that holds some out).
pub fn load_policy(dir: &Path) -> Result<(RunConfig, Sim, ActorCritic), LearnerError> {
    let (config, _, sim, model) = load_opened(&Checkpoint::open(dir)?)?;
    Ok((config, sim, model))
}

/// [`load_policy`] of a checkpoint already opened, with the text of its
/// `domain.toml` (what `learner export` digests).
pub fn load_opened(
    checkpoint: &Checkpoint,
) -> Result<(RunConfig, String, Sim, ActorCritic), LearnerError> {
    let dir = checkpoint.dir();
    let (config, domain_toml) = checkpoint.read_config()?;
    let domain =
        Domain::from_toml_str(&domain_toml, &dir.join("domain.toml").display().to_string())?;
    let sim = Sim::new(
        Arc::new(domain),
        config.eval_env(),
        &dir.join("config.toml").display().to_string(),
    )?;
    let shape = RunShape::new(config.train.method.input_kind(), &sim);
    let mut model = ActorCritic::new(
        &config.policy,
        shape.input_dim,
        shape.num_actions,
        Device::Cpu,
    );
    checkpoint.load_model(&mut model)?;
    Ok((config, domain_toml, sim, model))
}
