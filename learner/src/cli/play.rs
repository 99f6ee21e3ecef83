//! `learner play`: a person plays the user in the terminal against a
//! checkpoint's policy or a rule baseline.

use std::io::Write;

use dialnav_common::env::eval::RulePolicy;

use crate::cli::args::{EnvArgs, PlayArgs, PlayPolicy};
use crate::cli::validate;
use crate::policies::PolicyKind;
use crate::run::error::LearnerError;

/// `learner play`: the robot from a checkpoint or a baseline, the person at
/// `input` / `out` as the user.
pub fn run(
    args: &PlayArgs,
    input: &mut impl std::io::BufRead,
    out: &mut impl Write,
) -> Result<(), LearnerError> {
    let (sim, mut agent, kind) = match (&args.checkpoint, args.policy) {
        (Some(dir), _) => {
            // The checkpoint's own domain and `[env]`.
            let own = EnvArgs {
                domain: None,
                env_config: None,
            };
            let (sim, method, agent) = validate::learned_agent(None, Some(dir), &own)?;
            (sim, agent, PolicyKind::Learned(method))
        }
        (None, policy) => {
            let kind = PolicyKind::Rule(match policy {
                Some(PlayPolicy::RdSr) => RulePolicy::RdSr,
                _ => RulePolicy::RdEl,
            });
            let (sim, agent) = validate::agent(kind, None, &args.env)?;
            (sim, agent, kind)
        }
    };
    let house = validate::house(&sim, args.house.as_deref())?;
    crate::play::play(
        &sim,
        &mut *agent,
        kind.paper_name(),
        args.seed,
        house,
        input,
        out,
    )?;
    Ok(())
}
