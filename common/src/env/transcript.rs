//! An episode as text, in the paper's dialog example format: the task at
//! the start, each step's robot act, user acts and rooms, and the outcome.
//! `learner transcript` and the Python environment's `render()` both print
//! these lines, so the two read the same.

use crate::env::act::feedback_act;
use crate::env::eval::StepRecord;
use crate::env::ids::{EntityId, HouseId};
use crate::env::sim::{EnvState, Sim};

/// The task of the episode that `start` begins: the house and what the
/// user requires (each with the house's own value), then where robot and
/// user start. Two lines.
pub fn task_lines(sim: &Sim, start: &EnvState) -> [String; 2] {
    let d = sim.domain();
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
    [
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
    ]
}

/// One step: the robot's act, the user's dialog and navigation acts, the
/// rooms after it and its reward (three lines joined by newlines).
pub fn step_lines(sim: &Sim, house: HouseId, s: &StepRecord) -> String {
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

/// The outcome of the episode that ended in `end`: success or failure, its
/// length and how it ended, requirements delivered, proximity and the
/// return `ret`.
pub fn outcome_line(end: &EnvState, ret: f32) -> String {
    let stats = end.stats();
    let (delivered, required) = end.delivered_count();
    format!(
        "outcome: {} after {} steps ({}), {delivered}/{required} requirements delivered, proximity rate {:.2}, return {ret:.2}",
        if stats.success { "success" } else { "failure" },
        stats.length,
        if end.reported() {
            "reported"
        } else {
            "truncated"
        },
        stats.proximity_rate,
    )
}
