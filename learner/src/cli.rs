//! The `learner` command line.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};
use dialnav_common::eval::RulePolicy;

/// Learns and evaluates joint dialog-and-navigation policies on the paper's
/// real-estate agent domain.
#[derive(Debug, Parser)]
#[command(name = "learner", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Evaluate a policy on the fixed evaluation episodes and print a table
    /// (or JSON with --json).
    Eval(EvalArgs),
    /// Evaluate every rule-based policy and print one table; optionally
    /// write JSON and CSV.
    Baselines(BaselinesArgs),
    /// Print one episode as the paper's dialog example.
    Transcript(TranscriptArgs),
    /// Print the libtorch build this binary runs on, and check it loads.
    Info,
}

/// A policy the command line can name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyName {
    /// Uniformly random actions.
    Random,
    /// RD+P (episode length).
    RdEl,
    /// RD+P (success rate).
    RdSr,
}

impl From<PolicyName> for RulePolicy {
    fn from(p: PolicyName) -> RulePolicy {
        match p {
            PolicyName::Random => RulePolicy::Random,
            PolicyName::RdEl => RulePolicy::RdEl,
            PolicyName::RdSr => RulePolicy::RdSr,
        }
    }
}

/// Where the simulator's domain and config come from.
#[derive(Debug, Clone, Args)]
pub struct EnvArgs {
    /// Domain file (ENV_SPEC §1 schema); default: the paper's domain.
    #[arg(long, value_name = "FILE")]
    pub domain: Option<PathBuf>,
    /// Environment config TOML (EnvConfig fields); default: ENV_SPEC's values.
    #[arg(long, value_name = "FILE")]
    pub env_config: Option<PathBuf>,
}

/// `learner eval`.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// The policy to evaluate.
    #[arg(long, value_enum)]
    pub policy: PolicyName,
    /// Number of evaluation episodes.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// The evaluation set: episode i uses evaluation seed (S, i), never a
    /// training seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object on the last line instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub env: EnvArgs,
}

/// `learner baselines`.
#[derive(Debug, Clone, Args)]
pub struct BaselinesArgs {
    /// Number of evaluation episodes per policy.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// The evaluation set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write `baselines.json` and `baselines.csv` into this directory.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub env: EnvArgs,
}

/// `learner transcript`.
#[derive(Debug, Clone, Args)]
pub struct TranscriptArgs {
    /// The policy to run.
    #[arg(long, value_enum)]
    pub policy: PolicyName,
    /// Which evaluation episode (the same episode `eval --seed 0` plays as
    /// its episode S).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub env: EnvArgs,
}
