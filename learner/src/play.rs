//! `learner play`: a person plays the user in the terminal. They are told
//! their hidden requirements and where they stand; each turn shows what the
//! robot said or where it went, and they answer an inform they heard (yes,
//! no, or nothing) and move (follow the robot, stay, or walk to an adjacent
//! room). The simulator runs the robot and the rules (`Sim::step_person`);
//! the episode ends with the report, the reward and whether it succeeded.
//! Bad input gets a one-line hint and the same question again; `q` (or the
//! end of the input) quits.

use std::io::{BufRead, Write};

use dialnav_common::env::act::{Action, Feedback};
use dialnav_common::env::eval::Agent;
use dialnav_common::env::ids::{HouseId, RoomId};
use dialnav_common::env::seeds::eval_episode_seed;
use dialnav_common::env::sim::{EnvState, PersonMove, PersonReply, Sim};
use dialnav_common::env::tracker::Tracker;

use crate::run::error::LearnerError;

/// How a play ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Played {
    /// The robot reported, or the turns ran out.
    Over {
        /// A report with every requirement delivered.
        success: bool,
        /// The episode's return (step costs and the report's reward).
        reward: f32,
        /// Turns played.
        turns: u32,
    },
    /// The person quit (`q`, or the input ended).
    Quit,
}

/// One question's answer, or the person quitting.
enum Answer<T> {
    Given(T),
    Quit,
}

/// Asks `question` until `parse` accepts a line (a hint after each refusal);
/// `q`, `quit` or the end of the input quit.
fn ask<T>(
    input: &mut impl BufRead,
    out: &mut impl Write,
    question: &str,
    hint: &str,
    parse: impl Fn(&str) -> Option<T>,
) -> Result<Answer<T>, LearnerError> {
    loop {
        write!(out, "      {question} ")?;
        out.flush()?;
        let mut line = String::new();
        if input.read_line(&mut line)? == 0 {
            writeln!(out)?;
            return Ok(Answer::Quit);
        }
        let line = line.trim().to_lowercase();
        if line == "q" || line == "quit" {
            return Ok(Answer::Quit);
        }
        match parse(&line) {
            Some(v) => return Ok(Answer::Given(v)),
            None => writeln!(out, "      ? {hint}")?,
        }
    }
}

/// Plays episode `episode` of evaluation set 0 (in `house` if given) with
/// `agent` as the robot and the person at `input` / `out` as the user.
pub fn play(
    sim: &Sim,
    agent: &mut dyn Agent,
    name: &str,
    episode: u64,
    house: Option<HouseId>,
    input: &mut impl BufRead,
    out: &mut impl Write,
) -> Result<Played, LearnerError> {
    let d = sim.domain();
    let seed = eval_episode_seed(0, episode);
    let mut state = sim.new_state(seed);
    let mut obs = match house {
        Some(h) => sim.reset_in_house(&mut state, seed, h),
        None => sim.reset(&mut state, seed),
    };
    let h = state.house();
    agent.begin(&obs, h, seed);
    let mut tracker = Tracker::new(d.num_entities());
    writeln!(
        out,
        "You are the user, touring house {}; the robot runs {name}.",
        d.house(h).name
    )?;
    writeln!(out, "Your requirements (the robot does not know them):")?;
    for e in state.requirements() {
        let entity = &d.entities[e.index()];
        let wanted = &entity.values[usize::from(state.required_value(e).unwrap_or(0))];
        writeln!(
            out,
            "  - the {}'s {}: {wanted}",
            d.room_name(entity.room),
            entity.slot
        )?;
    }
    writeln!(
        out,
        "You are in the {}; the robot is in the {}.",
        d.room_name(state.user_room()),
        d.room_name(state.robot_room())
    )?;
    writeln!(
        out,
        "Each turn: answer an inform you hear with y (it meets your requirement), n (it does not) or Enter (no answer); then move: f (follow the robot), Enter or s (stay), or a room's name. q quits."
    )?;
    let mut reward = 0.0;
    loop {
        let action = agent.act(&obs, &tracker);
        let co = state.robot_room() == state.user_room();
        let said = action.act(d, h).to_string();
        let t = state.t() + 1;
        if co {
            writeln!(
                out,
                "t={t:>2}  Robot ({}): {said}",
                d.room_name(state.robot_room())
            )?;
        } else {
            writeln!(
                out,
                "t={t:>2}  Robot ({}, away from you): {said}{}",
                d.room_name(state.robot_room()),
                if matches!(action, Action::Inform(_)) {
                    " — you do not hear it"
                } else {
                    ""
                }
            )?;
        }
        let feedback = if co && matches!(action, Action::Inform(_)) {
            match ask(
                input,
                out,
                "Your answer [y/n/Enter]:",
                "type y (it meets your requirement), n (it does not), or press Enter for no answer; q quits",
                |l| match l {
                    "y" | "yes" => Some(Feedback::Positive),
                    "n" | "no" => Some(Feedback::Negative),
                    "" => Some(Feedback::None),
                    _ => None,
                },
            )? {
                Answer::Given(f) => f,
                Answer::Quit => return quit(out),
            }
        } else {
            Feedback::None
        };
        let user_move = if action == Action::Report {
            PersonMove::Stay
        } else {
            match ask_move(sim, &state, action, co, input, out)? {
                Answer::Given(m) => m,
                Answer::Quit => return quit(out),
            }
        };
        let step = sim.step_person(
            &mut state,
            action,
            PersonReply {
                feedback,
                user_move,
            },
        );
        tracker.update(action, step.observation.feedback);
        reward += step.reward;
        obs = step.observation;
        writeln!(
            out,
            "      → robot in the {}, you in the {}; reward {:+.2}",
            d.room_name(state.robot_room()),
            d.room_name(state.user_room()),
            step.reward
        )?;
        if step.done() {
            let (delivered, required) = state.delivered_count();
            let stats = state.stats();
            if step.terminated {
                writeln!(
                    out,
                    "The robot reported after {} turns: {delivered} of your {required} requirements delivered — {}.",
                    stats.length,
                    if stats.success {
                        "a success"
                    } else {
                        "not a success"
                    }
                )?;
            } else {
                writeln!(
                    out,
                    "The robot did not report within {} turns: not a success.",
                    stats.length
                )?;
            }
            writeln!(out, "Return: {reward:+.2}")?;
            return Ok(Played::Over {
                success: stats.success,
                reward,
                turns: stats.length,
            });
        }
    }
}

fn quit(out: &mut impl Write) -> Result<Played, LearnerError> {
    writeln!(out, "You quit.")?;
    Ok(Played::Quit)
}

/// Asks where the person goes: `f` (from the robot's room), stay, or a room
/// adjacent to theirs.
fn ask_move(
    sim: &Sim,
    state: &EnvState,
    action: Action,
    co: bool,
    input: &mut impl BufRead,
    out: &mut impl Write,
) -> Result<Answer<PersonMove>, LearnerError> {
    let d = sim.domain();
    let here = state.user_room();
    let adjacent: Vec<RoomId> = d.house(state.house()).adjacent[here.index()].clone();
    let names: Vec<&str> = adjacent.iter().map(|&r| d.room_name(r)).collect();
    let follow = if co {
        match action {
            Action::Guidance(r) | Action::Goto(r) => {
                format!("f: follow to the {}, ", d.room_name(r))
            }
            _ => "f: follow, ".into(),
        }
    } else {
        String::new()
    };
    let question = format!(
        "Where do you go? [{follow}Enter/s: stay, or {}]:",
        names.join(", ")
    );
    let hint = format!(
        "type {}s or press Enter to stay, or one of: {}; q quits",
        if co { "f to follow, " } else { "" },
        names.join(", ")
    );
    ask(input, out, &question, &hint, |l| match l {
        "" | "s" | "stay" => Some(PersonMove::Stay),
        "f" | "follow" if co => Some(PersonMove::Follow),
        name => adjacent
            .iter()
            .find(|&&r| d.room_name(r) == name)
            .map(|&r| PersonMove::Goto(r)),
    })
}

#[cfg(test)]
mod tests {
    use dialnav_common::env::eval::RulePolicy;

    use super::*;

    fn play_with(input: &str, episode: u64) -> (Played, String) {
        let sim = Sim::paper();
        let mut agent = RulePolicy::RdEl.agent(&sim);
        let mut out = Vec::new();
        let played = play(
            &sim,
            &mut agent,
            "RD+P (episode length)",
            episode,
            None,
            &mut input.as_bytes(),
            &mut out,
        )
        .unwrap();
        (played, String::from_utf8(out).unwrap())
    }

    #[test]
    fn a_person_who_follows_and_says_yes_reaches_the_end() {
        // An episode where the user starts with the robot; always "y" to an
        // inform, always follow ("y" is refused as a move and "f" as an
        // answer, so the two stay in step).
        let sim = Sim::paper();
        let episode = (0..100)
            .find(|&i| {
                let s = sim.new_state(eval_episode_seed(0, i));
                s.user_room() == s.robot_room()
            })
            .unwrap();
        let input = "y\nf\n".repeat(200);
        let (played, text) = play_with(&input, episode);
        let Played::Over { turns, .. } = played else {
            panic!("{text}")
        };
        assert!(text.contains("Your requirements"), "{text}");
        assert!(
            text.contains("The robot reported") || text.contains("did not report"),
            "{text}"
        );
        assert!(text.contains("Return: "), "{text}");
        assert!((1..=50).contains(&turns));
    }

    #[test]
    fn bad_input_gets_a_hint_and_the_same_question_and_q_quits() {
        let (played, text) = play_with("maybe\nnowhere\nq\n", 0);
        assert_eq!(played, Played::Quit);
        assert!(text.contains("? type"), "{text}");
        assert!(text.contains("You quit."), "{text}");
        // The end of the input quits as well, never a panic.
        let (played, _) = play_with("", 0);
        assert_eq!(played, Played::Quit);
    }
}
