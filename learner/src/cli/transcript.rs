//! `learner transcript`: one evaluation episode as the paper's dialog
//! example, turn by turn.

use std::io::Write;

use dialnav_common::env::eval::{Agent, StepRecord, run_episode};
use dialnav_common::env::seeds::eval_episode_seed;
use dialnav_common::env::sim::Sim;
use dialnav_common::env::transcript::{outcome_line, step_lines, task_lines};

use crate::cli::args::TranscriptArgs;
use crate::cli::validate;
use crate::run::error::LearnerError;

/// `learner transcript`: one episode as the paper's dialog example.
pub fn run(args: &TranscriptArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let kind = args.policy;
    let (sim, mut agent) = validate::agent(kind, args.checkpoint.as_deref(), &args.env)?;
    write_transcript(&sim, &mut *agent, kind.paper_name(), args.seed, out)
}

fn write_transcript(
    sim: &Sim,
    agent: &mut dyn Agent,
    name: &str,
    episode: u64,
    out: &mut impl Write,
) -> Result<(), LearnerError> {
    let seed = eval_episode_seed(0, episode);
    let start = sim.new_state(seed);
    let house = start.house();
    let mut lines = vec![format!(
        "{name} on evaluation episode {episode} (seed {seed:#018x})"
    )];
    lines.extend(task_lines(sim, &start));
    let mut ret = 0.0f32;
    let (end, _) = run_episode(sim, agent, seed, |_, s: &StepRecord| {
        ret += s.reward;
        lines.push(step_lines(sim, house, s));
    });
    lines.push(outcome_line(&end, ret));
    for line in lines {
        writeln!(out, "{line}")?;
    }
    Ok(())
}
