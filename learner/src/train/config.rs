//! The run configuration: one TOML file with `[env]`, `[ppo]`, `[policy]`
//! and `[train]` sections, every key optional (the paper's defaults), unknown
//! keys rejected, every field validated before use.

use std::path::Path;

use dialnav_common::agent::policy::PolicyConfig;
use dialnav_common::env::config::{ConfigError, EnvConfig};
use dialnav_common::env::domain::Domain;
use serde::{Deserialize, Serialize};

use crate::policies::Method;
use crate::train::ppo::PpoConfig;

/// The `[train]` section: the run's length, seed and evaluation schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// The method to train.
    pub method: Method,
    /// Environment steps to train for (the paper: 5,000,000).
    pub total_steps: u64,
    /// Seed of the weights, the training episodes and the action sampling.
    pub seed: u64,
    /// Evaluate every this many environment steps (the paper: 100,000).
    pub eval_interval: u64,
    /// Episodes per evaluation, arg-max policy, fixed evaluation seeds (the paper: 100).
    pub eval_episodes: usize,
    /// Houses the evaluations play, held out from training: with
    /// `env.houses` empty, training plays every other house of the domain
    /// ([`RunConfig::hold_out_houses`] writes them into `env.houses`).
    /// Empty (the paper): the evaluations play the training houses.
    pub eval_houses: Vec<String>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: Method::Joint,
            total_steps: 5_000_000,
            seed: 0,
            eval_interval: 100_000,
            eval_episodes: 100,
            eval_houses: Vec::new(),
        }
    }
}

/// A named starting point for a run config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// The paper's hyperparameters (section VI-B), constant learning rate.
    Paper,
    /// The paper's hyperparameters with the learning rate annealed linearly
    /// to 0 over `train.total_steps` (docs/RESULTS.md, "The annealed preset").
    Annealed,
    /// `annealed` with the discount γ = 0.999 instead of 0.99: the spec's
    /// reward and the success metric are undiscounted, and γ = 0.99 taxes a
    /// retry round about as much as its step costs (docs/RESULTS.md, "The
    /// tuned preset (γ = 0.999)").
    Tuned,
    /// Ours, not the paper's: for a 1,500,000-step budget (its
    /// `train.total_steps`). `tuned`'s discount with a constant learning
    /// rate, 16 environments, a target KL of 0.02, an entropy bonus of 0.01
    /// annealed linearly to 0, GAE's λ = 0.9, and about a third of the
    /// paper's update cost per env step: an LSTM of 128, 5 epochs, truncated
    /// BPTT over segments of 32 steps in minibatches of 512
    /// (docs/RESULTS.md, "The fast preset").
    Fast,
}

impl Preset {
    /// Every preset, in the order `--preset` lists them.
    pub const ALL: [Preset; 4] = [Preset::Paper, Preset::Annealed, Preset::Tuned, Preset::Fast];

    /// The preset of a command-line name.
    pub fn from_name(name: &str) -> Option<Preset> {
        Preset::ALL.into_iter().find(|p| p.name() == name)
    }

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Annealed => "annealed",
            Preset::Tuned => "tuned",
            Preset::Fast => "fast",
        }
    }

    /// The preset a run's config was made from: the one whose learning
    /// settings it has — everything but the method, the `[train]` length,
    /// seed and evaluation schedule, and what changes speed only (torch
    /// threads, the networks' layout, the sequence method, the update's
    /// precision, which the configs of older builds set to `false`) or
    /// follows the mode (the correction async mode resolves).
    /// `None`: a config of its own.
    pub fn of(config: &RunConfig) -> Option<Preset> {
        let learning = |c: &RunConfig| {
            let mut c = c.clone();
            c.train = TrainConfig::default();
            let base = PpoConfig::default();
            c.ppo.torch_threads = base.torch_threads;
            c.ppo.parallel_networks = base.parallel_networks;
            c.ppo.sequence = base.sequence;
            c.ppo.bf16 = base.bf16;
            c.ppo.advantages = None;
            c.ppo.ratio = None;
            c
        };
        let run = learning(config);
        Preset::ALL
            .into_iter()
            .find(|p| learning(&p.config()) == run)
    }

    /// The preset's run config.
    pub fn config(self) -> RunConfig {
        let mut c = RunConfig::default();
        if matches!(self, Preset::Annealed | Preset::Tuned) {
            c.ppo.lr_schedule = crate::train::ppo::Schedule::Linear;
        }
        if matches!(self, Preset::Tuned | Preset::Fast) {
            c.ppo.gamma = 0.999;
        }
        if self == Preset::Fast {
            c.ppo.num_envs = 16;
            c.ppo.minibatch_size = 512;
            c.ppo.bptt_steps = Some(32);
            c.ppo.n_epochs = 5;
            c.policy.hidden = 128;
            c.ppo.target_kl = Some(0.02);
            c.ppo.ent_coef = 0.01;
            c.ppo.ent_schedule = crate::train::ppo::Schedule::Linear;
            c.ppo.gae_lambda = 0.9;
            c.train.total_steps = 1_500_000;
        }
        c
    }
}

/// Everything a run needs besides the domain.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// The simulator.
    pub env: EnvConfig,
    /// RecurrentPPO.
    pub ppo: PpoConfig,
    /// The network.
    pub policy: PolicyConfig,
    /// Length, seed, evaluations.
    pub train: TrainConfig,
}

impl RunConfig {
    /// Reads and validates a run config file.
    pub fn load(path: &Path) -> Result<RunConfig, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: file.clone(),
            source,
        })?;
        RunConfig::from_toml_str(&text, &file)
    }

    /// Parses and validates run config TOML; `file` names it in errors.
    /// A top-level `preset = "NAME"` makes that preset the base: the file's
    /// other keys replace the preset's, key by key, and what it leaves out
    /// keeps the preset's value (without it, the paper's).
    pub fn from_toml_str(text: &str, file: &str) -> Result<RunConfig, ConfigError> {
        let parse = |message: String| ConfigError::Parse {
            file: file.to_owned(),
            message,
        };
        let mut table: toml::Table = toml::from_str(text).map_err(|e| parse(e.to_string()))?;
        let config: RunConfig = match table.remove("preset") {
            // Parsed from the text itself, so errors keep their lines.
            None => toml::from_str(text).map_err(|e| parse(e.to_string()))?,
            Some(name) => {
                let preset = name.as_str().and_then(Preset::from_name).ok_or_else(|| {
                    let names: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
                    ConfigError::Invalid {
                        file: file.to_owned(),
                        field: "preset".into(),
                        message: format!("{name}: must be one of {}", names.join(", ")),
                    }
                })?;
                let mut merged =
                    toml::Table::try_from(preset.config()).expect("run configs serialize");
                overlay(&mut merged, table);
                RunConfig::deserialize(merged).map_err(|e| parse(e.to_string()))?
            }
        };
        config.validate(file)?;
        Ok(config)
    }

    /// Checks every section.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let invalid = |field: String, message: String| ConfigError::Invalid {
            file: file.to_owned(),
            field,
            message,
        };
        self.env.validate(file).map_err(|e| match e {
            ConfigError::Invalid { field, message, .. } => invalid(format!("env.{field}"), message),
            other => other,
        })?;
        self.ppo
            .validate()
            .map_err(|e| invalid(format!("ppo.{}", e.field), e.message))?;
        self.policy
            .validate()
            .map_err(|e| invalid(format!("policy.{}", e.field), e.message))?;
        let t = &self.train;
        if t.total_steps == 0 {
            return Err(invalid(
                "train.total_steps".into(),
                "must be at least 1".into(),
            ));
        }
        if t.eval_interval == 0 {
            return Err(invalid(
                "train.eval_interval".into(),
                "must be at least 1".into(),
            ));
        }
        if t.eval_episodes == 0 {
            return Err(invalid(
                "train.eval_episodes".into(),
                "must be at least 1".into(),
            ));
        }
        for (i, name) in t.eval_houses.iter().enumerate() {
            if t.eval_houses[..i].contains(name) {
                return Err(invalid(
                    "train.eval_houses".into(),
                    format!("house \"{name}\" is listed twice"),
                ));
            }
            if self.env.houses.contains(name) {
                return Err(invalid(
                    "train.eval_houses".into(),
                    format!(
                        "house \"{name}\" is also in env.houses: a held-out house is not trained on"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Holds `train.eval_houses` out of training on `domain`: each must be
    /// one of its houses, and where `env.houses` is empty it becomes every
    /// other house (at least one must be left), so actors, checkpoints and
    /// the run's `config.toml` all say what training plays.
    pub fn hold_out_houses(&mut self, domain: &Domain, file: &str) -> Result<(), ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            file: file.to_owned(),
            field: "train.eval_houses".into(),
            message,
        };
        let held = &self.train.eval_houses;
        if held.is_empty() {
            return Ok(());
        }
        for name in held {
            if domain.house_by_name(name).is_none() {
                return Err(invalid(format!(
                    "house \"{name}\" is not in the domain {}",
                    domain.source
                )));
            }
        }
        if self.env.houses.is_empty() {
            self.env.houses = domain
                .houses
                .iter()
                .map(|h| h.name.clone())
                .filter(|n| !held.contains(n))
                .collect();
            if self.env.houses.is_empty() {
                return Err(invalid(format!(
                    "holds out every house of {}: none is left to train on",
                    domain.source
                )));
            }
        }
        Ok(())
    }

    /// The `[env]` the evaluations play: `env` on `train.eval_houses` when
    /// the run holds houses out, else `env` itself.
    pub fn eval_env(&self) -> EnvConfig {
        let mut env = self.env.clone();
        if !self.train.eval_houses.is_empty() {
            env.houses = self.train.eval_houses.clone();
        }
        env
    }

    /// The config as TOML (what a run directory and checkpoints record).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("run configs serialize")
    }
}

/// `top`'s keys over `base`'s: tables merge key by key, any other value
/// replaces the base's.
fn overlay(base: &mut toml::Table, top: toml::Table) {
    for (key, value) in top {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(below)), toml::Value::Table(above)) => overlay(below, above),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_file_may_start_from_a_preset() {
        let c = RunConfig::from_toml_str(
            "preset = \"tuned\"\n[train]\neval_interval = 50000\n[ppo]\nn_epochs = 4\n",
            "t",
        )
        .unwrap();
        let mut want = Preset::Tuned.config();
        want.train.eval_interval = 50_000;
        want.ppo.n_epochs = 4;
        assert_eq!(c, want);
        assert_eq!(
            Preset::of(&RunConfig::from_toml_str("preset = \"fast\"", "t").unwrap()),
            Some(Preset::Fast)
        );
        // The fully resolved config, without the key, reads back the same.
        assert_eq!(RunConfig::from_toml_str(&c.to_toml(), "t").unwrap(), c);
        assert!(!c.to_toml().contains("preset"));
        for (text, says) in [
            (
                "preset = \"fastest\"",
                "field `preset`: \"fastest\": must be one of paper, annealed, tuned, fast",
            ),
            ("preset = 3", "field `preset`"),
            ("preset = \"tuned\"\n[ppo]\nno_such_key = 1", "no_such_key"),
            ("preset = \"tuned\"\n[ppo]\nn_epochs = 0", "ppo.n_epochs"),
        ] {
            let e = RunConfig::from_toml_str(text, "t").unwrap_err().to_string();
            assert!(e.contains(says), "{text}: {e}");
        }
    }

    /// Two of the paper's ten houses held out: training plays the other
    /// eight, evaluations the two; a house not in the domain, one listed
    /// twice, one also trained on, or all ten held out are refused naming
    /// `train.eval_houses`.
    #[test]
    fn eval_houses_are_held_out_of_training() {
        let domain = Domain::paper();
        let names: Vec<String> = domain.houses.iter().map(|h| h.name.clone()).collect();
        let mut c = RunConfig::default();
        c.train.eval_houses = names[8..].to_vec();
        c.validate("t").unwrap();
        c.hold_out_houses(&domain, "t").unwrap();
        assert_eq!(c.env.houses, names[..8]);
        assert_eq!(c.eval_env().houses, names[8..]);
        assert_eq!(RunConfig::default().eval_env(), EnvConfig::default());
        let refused = |eval: Vec<String>, env: Vec<String>| {
            let mut c = RunConfig::default();
            c.train.eval_houses = eval;
            c.env.houses = env;
            let e = c
                .validate("t")
                .and_then(|()| c.clone().hold_out_houses(&domain, "t"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("train.eval_houses"), "{e}");
            e
        };
        assert!(refused(vec!["nowhere".into()], vec![]).contains("nowhere"));
        assert!(refused(vec![names[0].clone(), names[0].clone()], vec![]).contains("twice"));
        assert!(refused(vec![names[0].clone()], vec![names[0].clone()]).contains("env.houses"));
        assert!(refused(names.clone(), vec![]).contains("none is left"));
    }

    #[test]
    fn a_runs_preset_is_recognised_from_its_learning_settings() {
        for preset in Preset::ALL {
            let mut c = preset.config();
            c.train.seed = 7;
            c.train.total_steps = 1_000_000;
            c.train.method = Method::DpP;
            c.ppo.torch_threads = 1;
            c.ppo.resolve_for(crate::train::ppo::Chunks::Lagging);
            assert_eq!(Preset::of(&c), Some(preset), "{preset:?}");
            // Either precision: a run of an older build says `bf16 = false`.
            for bf16 in [crate::train::ppo::Bf16::Off, crate::train::ppo::Bf16::On] {
                let mut other = c.clone();
                other.ppo.bf16 = bf16;
                assert_eq!(Preset::of(&other), Some(preset), "{preset:?} {bf16:?}");
            }
            c.ppo.clip_range = 0.2;
            assert_eq!(Preset::of(&c), None, "{preset:?} with another clip range");
        }
    }

    #[test]
    fn presets_change_only_what_they_name() {
        use crate::train::ppo::Schedule;
        let paper = Preset::Paper.config();
        assert_eq!(paper, RunConfig::default());
        let annealed = Preset::Annealed.config();
        assert_eq!(annealed.ppo.lr_schedule, Schedule::Linear);
        let tuned = Preset::Tuned.config();
        assert_eq!(tuned.ppo.gamma, 0.999);
        assert_eq!(
            RunConfig {
                ppo: PpoConfig {
                    gamma: paper.ppo.gamma,
                    ..tuned.ppo.clone()
                },
                ..tuned.clone()
            },
            annealed
        );
        let fast = Preset::Fast.config();
        assert_eq!(
            RunConfig {
                ppo: PpoConfig {
                    lr_schedule: Schedule::Constant,
                    ..tuned.ppo.clone()
                },
                ..tuned.clone()
            },
            RunConfig {
                ppo: PpoConfig {
                    num_envs: paper.ppo.num_envs,
                    minibatch_size: paper.ppo.minibatch_size,
                    bptt_steps: None,
                    n_epochs: paper.ppo.n_epochs,
                    target_kl: None,
                    ent_coef: paper.ppo.ent_coef,
                    ent_schedule: paper.ppo.ent_schedule,
                    gae_lambda: paper.ppo.gae_lambda,
                    ..fast.ppo.clone()
                },
                train: TrainConfig::default(),
                policy: PolicyConfig::default(),
                ..fast.clone()
            },
            "fast is tuned's discount at a constant rate plus what it names"
        );
        assert_eq!(fast.policy.hidden, 128);
        assert_eq!(fast.ppo.bptt_steps, Some(32));
        assert_eq!(fast.train.total_steps, 1_500_000);
        assert_eq!(fast.ppo.n_epochs, 5);
        assert_eq!(fast.ppo.target_kl, Some(0.02));
        assert_eq!(fast.ppo.gae_lambda, 0.9);
        for preset in Preset::ALL {
            preset.config().validate("preset").unwrap();
        }
    }

    #[test]
    fn empty_file_is_the_paper() {
        let c = RunConfig::from_toml_str("", "run.toml").unwrap();
        assert_eq!(c, RunConfig::default());
        assert_eq!(c.train.total_steps, 5_000_000);
        assert_eq!(c.ppo.num_envs, 32);
    }

    #[test]
    fn errors_name_section_and_field() {
        let e = RunConfig::from_toml_str("[ppo]\nclip_range = -1.0\n", "run.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("run.toml") && e.contains("ppo.clip_range"),
            "{e}"
        );
        let e = RunConfig::from_toml_str("[env]\np_nav_success = 2.0\n", "run.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("env.p_nav_success"), "{e}");
        let e = RunConfig::from_toml_str("[train]\nspeed = 1\n", "run.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("speed"), "{e}");
        let e = RunConfig::from_toml_str("[train]\nmethod = \"dqn\"\n", "run.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("dqn"), "{e}");
    }

    #[test]
    fn round_trips_through_toml() {
        let mut c = RunConfig::default();
        c.train.method = Method::DpP;
        c.env.max_steps = 20;
        assert_eq!(RunConfig::from_toml_str(&c.to_toml(), "x").unwrap(), c);
    }
}
