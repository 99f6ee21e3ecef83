//! Running policies on episodes: one episode with a per-step hook (for
//! transcripts), and an evaluation on the fixed evaluation seeds.

use crate::env::act::{Action, Feedback, UserMove};
use crate::env::baselines::{RandomPolicy, RdPolicy, RdVariant};
use crate::env::ids::{HouseId, RoomId};
use crate::env::seeds::{eval_episode_seed, policy_seed};
use crate::env::sim::{EnvState, EpisodeStats, Observation, Sim, Step};
use crate::env::stats::EvalReport;
use crate::env::tracker::Tracker;

/// A policy that acts on what the robot sees, one episode at a time.
pub trait Agent {
    /// A new episode begins in house `house` (the robot knows which house
    /// it shows) with `first` observed; `episode_seed` seeds any randomness
    /// of the agent's own.
    fn begin(&mut self, first: &Observation, house: HouseId, episode_seed: u64);
    /// The next action.
    fn act(&mut self, obs: &Observation, tracker: &Tracker) -> Action;
}

/// The rule-based policies, by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RulePolicy {
    /// Uniformly random actions.
    Random,
    /// RD+P (episode length).
    RdEl,
    /// RD+P (success rate).
    RdSr,
}

impl RulePolicy {
    /// Every rule-based policy, in the order tables list them.
    pub const ALL: [RulePolicy; 3] = [RulePolicy::Random, RulePolicy::RdEl, RulePolicy::RdSr];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            RulePolicy::Random => "random",
            RulePolicy::RdEl => "rd-el",
            RulePolicy::RdSr => "rd-sr",
        }
    }

    /// The paper's name.
    pub fn paper_name(self) -> &'static str {
        match self {
            RulePolicy::Random => "Random",
            RulePolicy::RdEl => "RD+P (episode length)",
            RulePolicy::RdSr => "RD+P (success rate)",
        }
    }

    /// An agent of this policy for a simulator.
    pub fn agent(self, sim: &Sim) -> RuleAgent {
        let c = sim.config();
        let rd = |v| {
            RuleAgent::Rd(RdPolicy::new(
                v,
                sim.domain(),
                c.num_requirements,
                c.rd_max_repeats,
            ))
        };
        match self {
            RulePolicy::Random => RuleAgent::Random(RandomPolicy::new(sim.actions(), 0)),
            RulePolicy::RdEl => rd(RdVariant::EpisodeLength),
            RulePolicy::RdSr => rd(RdVariant::SuccessRate),
        }
    }
}

/// A rule-based agent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RuleAgent {
    /// Uniformly random.
    Random(RandomPolicy),
    /// RD+P, either variant.
    Rd(RdPolicy),
}

impl Agent for RuleAgent {
    fn begin(&mut self, first: &Observation, _house: HouseId, episode_seed: u64) {
        match self {
            RuleAgent::Random(p) => p.reset(policy_seed(episode_seed)),
            RuleAgent::Rd(p) => p.reset(first.robot_room),
        }
    }

    fn act(&mut self, obs: &Observation, tracker: &Tracker) -> Action {
        match self {
            RuleAgent::Random(p) => p.act(),
            RuleAgent::Rd(p) => p.act(obs, tracker),
        }
    }
}

/// One step as a transcript shows it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRecord {
    /// The robot's action.
    pub action: Action,
    /// The user's feedback.
    pub feedback: Feedback,
    /// How the user moved.
    pub user_move: UserMove,
    /// The robot's room after the step.
    pub robot_room: RoomId,
    /// The user's room after the step.
    pub user_room: RoomId,
    /// The step's reward.
    pub reward: f32,
    /// The step counter after the step.
    pub t: u32,
}

/// One step of `state` with `action`, the tracker updated, and the step
/// as a transcript shows it (who moved where, what the user said).
pub fn step_recorded(
    sim: &Sim,
    state: &mut EnvState,
    tracker: &mut Tracker,
    action: Action,
) -> (Step, StepRecord) {
    let user_before = state.user_room();
    let step = sim.step(state, action);
    tracker.update(action, step.observation.feedback);
    let user_room = state.user_room();
    let record = StepRecord {
        action,
        feedback: step.observation.feedback,
        user_move: if user_room == user_before {
            UserMove::Stay(user_room)
        } else {
            UserMove::Goto(user_room)
        },
        robot_room: state.robot_room(),
        user_room,
        reward: step.reward,
        t: step.observation.t,
    };
    (step, record)
}

/// Plays one episode of `seed`; `on_step` sees each step with the state
/// after it. Returns the final state and the episode's metrics.
pub fn run_episode(
    sim: &Sim,
    agent: &mut (impl Agent + ?Sized),
    seed: u64,
    mut on_step: impl FnMut(&EnvState, &StepRecord),
) -> (EnvState, EpisodeStats) {
    let mut state = sim.new_state(seed);
    let mut tracker = Tracker::new(sim.domain().num_entities());
    let mut obs = sim.reset(&mut state, seed);
    agent.begin(&obs, state.house(), seed);
    loop {
        let action = agent.act(&obs, &tracker);
        let (step, record) = step_recorded(sim, &mut state, &mut tracker, action);
        on_step(&state, &record);
        obs = step.observation;
        if step.done() {
            let stats = state.stats();
            return (state, stats);
        }
    }
}

/// Evaluates `agent` on `episodes` episodes of the evaluation set
/// `eval_seed` (ENV_SPEC §8) and returns each episode's metrics.
pub fn evaluate(
    sim: &Sim,
    agent: &mut impl Agent,
    episodes: usize,
    eval_seed: u64,
) -> Vec<EpisodeStats> {
    (0..episodes as u64)
        .map(|i| run_episode(sim, agent, eval_episode_seed(eval_seed, i), |_, _| {}).1)
        .collect()
}

/// Evaluates a rule policy and summarizes.
pub fn evaluate_rule(sim: &Sim, policy: RulePolicy, episodes: usize, eval_seed: u64) -> EvalReport {
    let mut agent = policy.agent(sim);
    EvalReport::from_episodes(
        policy.name(),
        &evaluate(sim, &mut agent, episodes, eval_seed),
    )
}
