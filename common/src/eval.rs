//! Running policies on episodes: one episode with a per-step hook (for
//! transcripts), and an evaluation on the fixed evaluation seeds.

use crate::act::{Action, Feedback, UserMove};
use crate::baselines::{RandomPolicy, RdPolicy, RdVariant};
use crate::ids::RoomId;
use crate::metrics::EvalReport;
use crate::seeds::{eval_episode_seed, policy_seed};
use crate::sim::{EnvState, EpisodeStats, Observation, Sim};
use crate::tracker::Tracker;

/// A policy that acts on what the robot sees, one episode at a time.
pub trait Agent {
    /// A new episode begins with `first` observed; `episode_seed` seeds any
    /// randomness of the agent's own.
    fn begin(&mut self, first: &Observation, episode_seed: u64);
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
    fn begin(&mut self, first: &Observation, episode_seed: u64) {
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

/// Plays one episode of `seed`; `on_step` sees each step with the state
/// after it. Returns the final state and the episode's metrics.
pub fn run_episode(
    sim: &Sim,
    agent: &mut impl Agent,
    seed: u64,
    mut on_step: impl FnMut(&EnvState, &StepRecord),
) -> (EnvState, EpisodeStats) {
    let mut state = sim.new_state(seed);
    let mut tracker = Tracker::new(sim.domain().num_entities());
    let mut obs = sim.reset(&mut state, seed);
    agent.begin(&obs, seed);
    loop {
        let action = agent.act(&obs, &tracker);
        let user_before = state.user_room();
        let step = sim.step(&mut state, action);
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

/// A learned policy as an [`Agent`]: the model, its recurrent state and the
/// previous action (for the input encoding). Arg-max or sampled. For the
/// DP+P input the model takes dialog decisions (E informs and report) and an
/// inform about another room runs the planner first (ENV_SPEC §7); the model
/// is consulted only at decisions.
#[derive(Debug)]
pub struct ModelAgent {
    model: crate::policy::ActorCritic,
    layout: crate::input::InputLayout,
    state: crate::policy::RecurrentState,
    prev_action: Option<Action>,
    start: bool,
    greedy: bool,
    rng: rand_xoshiro::Xoshiro256PlusPlus,
    buf: Vec<f32>,
    /// DP+P: the planner toward the room of the pending inform, and the inform.
    pending: Option<(crate::baselines::Planner, Action)>,
    entity_rooms: Vec<RoomId>,
}

impl ModelAgent {
    /// Wraps `model` for the input `kind` of `sim`; `greedy` takes the
    /// arg-max action (the paper's evaluation), else samples.
    pub fn new(
        model: crate::policy::ActorCritic,
        sim: &Sim,
        kind: crate::input::InputKind,
        greedy: bool,
    ) -> ModelAgent {
        use rand::SeedableRng;
        let layout = crate::input::InputLayout::new(kind, sim.actions(), sim.config().max_steps);
        ModelAgent {
            state: model.zero_state(1),
            model,
            buf: vec![0.0; layout.dim],
            layout,
            prev_action: None,
            start: true,
            greedy,
            rng: rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(0),
            pending: None,
            entity_rooms: sim.domain().entities.iter().map(|e| e.room).collect(),
        }
    }

    /// The model's choice for this observation.
    fn decide(&mut self, obs: &Observation, tracker: &Tracker) -> usize {
        use rand::RngExt;
        self.layout
            .encode(obs, tracker, self.prev_action, &mut self.buf);
        let x = tch::Tensor::from_slice(&self.buf).view([1, self.layout.dim as i64]);
        let starts = tch::Tensor::from_slice(&[f32::from(u8::from(self.start))]);
        let (logits, _, next) = self.model.step(&x, &starts, &self.state);
        self.state = next;
        self.start = false;
        if self.greedy {
            return logits.argmax(-1, false).int64_value(&[0]) as usize;
        }
        let probs: Vec<f32> =
            Vec::try_from(logits.softmax(-1, tch::Kind::Float).flatten(0, -1)).expect("f32 logits");
        crate::rollout::sample_categorical(&probs, self.rng.random::<f32>())
    }
}

impl Agent for ModelAgent {
    fn begin(&mut self, _first: &Observation, episode_seed: u64) {
        use rand::SeedableRng;
        self.state = self.model.zero_state(1);
        self.prev_action = None;
        self.start = true;
        self.pending = None;
        self.rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(policy_seed(episode_seed));
    }

    fn act(&mut self, obs: &Observation, tracker: &Tracker) -> Action {
        let action = match self.layout.kind {
            crate::input::InputKind::Joint => {
                let index = self.decide(obs, tracker);
                self.layout
                    .actions()
                    .decode(index)
                    .expect("the model has A outputs")
            }
            crate::input::InputKind::DpP => {
                if self.pending.is_none() {
                    let d = self.decide(obs, tracker);
                    let target = if d < self.entity_rooms.len() {
                        Action::Inform(crate::ids::EntityId::from_index(d))
                    } else {
                        Action::Report
                    };
                    let room = match target {
                        Action::Inform(e) => self.entity_rooms[e.index()],
                        _ => obs.robot_room,
                    };
                    let n = self.layout.num_rooms();
                    self.pending = Some((crate::baselines::Planner::new(room, n), target));
                }
                let (planner, target) = self.pending.as_mut().expect("set above");
                match planner.next(obs.robot_room) {
                    Some(a) => a,
                    None => {
                        let t = *target;
                        self.pending = None;
                        t
                    }
                }
            }
        };
        self.prev_action = Some(action);
        action
    }
}
