//! `learner transcript`: one evaluation episode as the paper's dialog
//! example, turn by turn.

use std::io::Write;

use dialnav_common::env::act::{Action, feedback_act};
use dialnav_common::env::eval::{Agent, StepRecord, run_episode};
use dialnav_common::env::ids::{EntityId, HouseId};
use dialnav_common::env::seeds::eval_episode_seed;
use dialnav_common::env::sim::Sim;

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
    let d = sim.domain();
    let start = sim.new_state(seed);
    let house = start.house();
    let requirements: Vec<String> = start
        .requirements()
        .map(|e: EntityId| {
            let entity = &d.entities[e.index()];
            let wanted = &entity.values[usize::from(start.required_value(e).unwrap_or(0))];
            format!(
                "{}-{}={} (house: {})",
                d.room_name(entity.room),
                entity.slot,
                wanted,
                d.value_name(house, e)
            )
        })
        .collect();
    let mut lines = vec![
        format!("{name} on evaluation episode {episode} (seed {seed:#018x})"),
        format!(
            "house {}; the user requires {}",
            d.house(house).name,
            requirements.join(", ")
        ),
        format!(
            "start: robot in {}, user in {}",
            d.room_name(start.robot_room()),
            d.room_name(start.user_room())
        ),
    ];
    let mut ret = 0.0f32;
    let mut last = Action::Stay;
    let (end, stats) = run_episode(sim, agent, seed, |_, s: &StepRecord| {
        ret += s.reward;
        last = s.action;
        lines.push(step_lines(sim, house, s));
    });
    let (delivered, required) = end.delivered_count();
    lines.push(format!(
        "outcome: {} after {} steps ({}), {delivered}/{required} requirements delivered, proximity rate {:.2}, return {ret:.2}",
        if stats.success { "success" } else { "failure" },
        stats.length,
        if last == Action::Report { "reported" } else { "truncated" },
        stats.proximity_rate,
    ));
    for line in lines {
        writeln!(out, "{line}")?;
    }
    Ok(())
}

fn step_lines(sim: &Sim, house: HouseId, s: &StepRecord) -> String {
    let d = sim.domain();
    format!(
        "t={:>2}  Robot: [{}]\n      User:  [{}] [{}]\n      rooms: robot {}, user {}; reward {:+.2}",
        s.t,
        s.action.act(d, house),
        feedback_act(d, house, s.action, s.feedback),
        s.user_move.act(d),
        d.room_name(s.robot_room),
        d.room_name(s.user_room),
        s.reward,
    )
}
