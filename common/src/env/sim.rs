//! The simulator, exactly ENV_SPEC §2–5: episode start, one step, what the
//! robot observes.
//!
//! [`Sim`] is the immutable part (domain, config, the split, precomputed
//! Bernoulli draws) shared by any number of [`EnvState`]s, which are plain
//! data: an episode's hidden state and its own random generator. Functions
//! take the state they change; nothing here allocates per step.

use std::sync::Arc;

use rand::distr::{Bernoulli, Distribution};
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use crate::env::act::{Action, ActionSpace, Feedback};
use crate::env::config::{ConfigError, EnvConfig};
use crate::env::domain::{Domain, MAX_ENTITIES};
use crate::env::ids::{EntityId, HouseId, RoomId};

/// The step cost of every step but a report (ENV_SPEC §4).
pub const STEP_COST: f32 = -0.01;

/// A domain and a config, checked against each other and compiled for
/// stepping.
#[derive(Debug, Clone)]
pub struct Sim {
    domain: Arc<Domain>,
    config: EnvConfig,
    split: Vec<HouseId>,
    /// `entity_room[e]`: the room of entity e.
    entity_room: Vec<RoomId>,
    p_start_with_robot: Bernoulli,
    p_hear_same_room: Bernoulli,
    p_hear_other_room: Bernoulli,
    p_feedback_flip: Bernoulli,
    p_nav_success: Bernoulli,
    p_user_follow_noise: Bernoulli,
    p_user_follow_unguided: Bernoulli,
    p_user_wander: Bernoulli,
}

/// One episode's hidden state (ENV_SPEC §2) and its random generator.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvState {
    rng: Xoshiro256PlusPlus,
    house: HouseId,
    robot: RoomId,
    user: RoomId,
    follow_target: Option<RoomId>,
    /// Q as a mask over entity indices.
    required: u64,
    /// `required_value[e]`: the required value index of e (meaningful where e ∈ Q).
    #[serde(with = "serde_big_array")]
    required_value: [u8; MAX_ENTITIES],
    /// D as a mask over entity indices.
    delivered: u64,
    t: u32,
    /// Steps after which robot and user shared a room.
    together_steps: u32,
    done: bool,
    /// The episode ended by a report.
    reported: bool,
}

/// What the robot observes after a step or at reset (ENV_SPEC §5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Observation {
    /// The robot's room.
    pub robot_room: RoomId,
    /// Whether the user is in the robot's room.
    pub user_present: bool,
    /// The user's feedback on this step's action.
    pub feedback: Feedback,
    /// The step counter.
    pub t: u32,
}

/// The outcome of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// What the robot observes now.
    pub observation: Observation,
    /// The step's reward.
    pub reward: f32,
    /// The episode ended by a report.
    pub terminated: bool,
    /// The episode reached `max_steps` without a report.
    pub truncated: bool,
}

impl Step {
    /// The episode is over, either way.
    #[inline]
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// The per-episode metrics of ENV_SPEC §8.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// The episode ended with a report and D = Q.
    pub success: bool,
    /// Environment steps (a truncated episode counts `max_steps`).
    pub length: u32,
    /// Steps after which robot and user shared a room, over the length.
    pub proximity_rate: f64,
}

/// Serde for the fixed-size required-value array (serde derives arrays up to 32).
mod serde_big_array {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use crate::env::domain::MAX_ENTITIES;

    pub fn serialize<S: Serializer>(a: &[u8; MAX_ENTITIES], s: S) -> Result<S::Ok, S::Error> {
        a.as_slice().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[u8; MAX_ENTITIES], D::Error> {
        let v = Vec::<u8>::deserialize(d)?;
        v.try_into()
            .map_err(|v: Vec<u8>| serde::de::Error::invalid_length(v.len(), &"64 required values"))
    }
}

#[inline]
fn bit(e: EntityId) -> u64 {
    1u64 << e.index()
}

impl Sim {
    /// Checks `config` against `domain` and compiles both; `config_source`
    /// names the config in errors.
    pub fn new(
        domain: Arc<Domain>,
        config: EnvConfig,
        config_source: &str,
    ) -> Result<Sim, ConfigError> {
        config.validate_for(&domain, config_source)?;
        let split = if config.houses.is_empty() {
            (0..domain.houses.len()).map(HouseId::from_index).collect()
        } else {
            config
                .houses
                .iter()
                .filter_map(|name| domain.house_by_name(name))
                .collect()
        };
        let p = |x: f64| Bernoulli::new(x).expect("probabilities are validated");
        Ok(Sim {
            entity_room: domain.entities.iter().map(|e| e.room).collect(),
            split,
            p_start_with_robot: p(config.p_user_start_with_robot),
            p_hear_same_room: p(config.p_hear_same_room),
            p_hear_other_room: p(config.p_hear_other_room),
            p_feedback_flip: p(config.p_feedback_flip),
            p_nav_success: p(config.p_nav_success),
            p_user_follow_noise: p(config.p_user_follow_noise),
            p_user_follow_unguided: p(config.p_user_follow_unguided),
            p_user_wander: p(config.p_user_wander),
            domain,
            config,
        })
    }

    /// The paper's domain with the spec's defaults.
    pub fn paper() -> Sim {
        Sim::new(
            Arc::new(Domain::paper()),
            EnvConfig::default(),
            "<defaults>",
        )
        .expect("the defaults are valid for the paper's domain (tested)")
    }

    /// The domain.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    /// The domain, shared.
    pub fn domain_arc(&self) -> Arc<Domain> {
        self.domain.clone()
    }

    /// The config.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The action space.
    pub fn actions(&self) -> ActionSpace {
        ActionSpace::of(&self.domain)
    }

    /// A fresh state at the start of the episode of `seed`.
    pub fn new_state(&self, seed: u64) -> EnvState {
        let mut state = EnvState {
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            house: HouseId(0),
            robot: self.domain.entrance,
            user: self.domain.entrance,
            follow_target: None,
            required: 0,
            required_value: [0; MAX_ENTITIES],
            delivered: 0,
            t: 0,
            together_steps: 0,
            done: false,
            reported: false,
        };
        self.reset(&mut state, seed);
        state
    }

    /// Starts the episode of `seed` in `state` (ENV_SPEC §2, draws in the
    /// spec's order) and returns the first observation.
    pub fn reset(&self, state: &mut EnvState, seed: u64) -> Observation {
        let rng = &mut state.rng;
        *rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let d = &*self.domain;
        // 1. The house, uniformly from the split.
        state.house = self.split[rng.random_range(0..self.split.len())];
        // 2. Q: distinct entities uniformly without replacement, each with a
        //    required value uniform over its slot's values.
        state.required = 0;
        let e_count = d.num_entities();
        for _ in 0..self.config.num_requirements {
            let e = loop {
                let e = EntityId::from_index(rng.random_range(0..e_count));
                if state.required & bit(e) == 0 {
                    break e;
                }
            };
            state.required |= bit(e);
            let values = d.entities[e.index()].values.len();
            state.required_value[e.index()] = rng.random_range(0..values) as u8;
        }
        // 3. The robot at the entrance.
        state.robot = d.entrance;
        // 4. The user with it, or in one of the other rooms uniformly.
        let n = d.num_rooms();
        state.user = if n == 1 || self.p_start_with_robot.sample(rng) {
            d.entrance
        } else {
            let k = rng.random_range(0..n - 1);
            RoomId::from_index(if k < d.entrance.index() { k } else { k + 1 })
        };
        state.follow_target = None;
        state.delivered = 0;
        state.t = 0;
        state.together_steps = 0;
        state.done = false;
        state.reported = false;
        state.observation(Feedback::None)
    }

    /// One step of ENV_SPEC §4. Panics if the episode is already over.
    pub fn step(&self, s: &mut EnvState, action: Action) -> Step {
        let co = Self::begin_step(s);
        let mut feedback = Feedback::None;
        let mut reward = STEP_COST;
        let mut terminated = false;
        let mut was_goto = false;
        let house = &self.domain.houses[s.house.index()];
        match action {
            Action::Inform(e) => {
                if co {
                    let p = if self.entity_room[e.index()] == s.robot {
                        &self.p_hear_same_room
                    } else {
                        &self.p_hear_other_room
                    };
                    if p.sample(&mut s.rng) && s.required & bit(e) != 0 {
                        s.delivered |= bit(e);
                        let matches = house.values[e.index()] == s.required_value[e.index()];
                        let flipped = self.p_feedback_flip.sample(&mut s.rng);
                        feedback = if matches != flipped {
                            Feedback::Positive
                        } else {
                            Feedback::Negative
                        };
                    }
                }
            }
            Action::Guidance(r) => {
                if co && r != s.robot {
                    s.follow_target = Some(r);
                }
            }
            // A goto to the robot's own room moves nobody (as stay); it is
            // still a goto, so the user does not wander after it.
            Action::Goto(r) if r == s.robot => was_goto = true,
            Action::Goto(r) => {
                was_goto = true;
                let next = self.navigate(s, r);
                if co {
                    if s.follow_target == Some(r) {
                        if !self.p_user_follow_noise.sample(&mut s.rng) {
                            s.user = next;
                        } else {
                            let k = s.rng.random_range(0..self.domain.num_rooms() - 1);
                            s.user = RoomId::from_index(if k < next.index() { k } else { k + 1 });
                        }
                    } else {
                        if self.p_user_follow_unguided.sample(&mut s.rng) {
                            s.user = next;
                        }
                        s.follow_target = None;
                    }
                }
                if s.user == r || s.robot != s.user {
                    s.follow_target = None;
                }
            }
            Action::Stay => {}
            Action::Report => {
                terminated = true;
                reward = Self::report_reward(s);
            }
        }
        if !terminated && !was_goto && s.robot == s.user && self.p_user_wander.sample(&mut s.rng) {
            let adjacent = &house.adjacent[s.user.index()];
            if !adjacent.is_empty() {
                s.user = adjacent[s.rng.random_range(0..adjacent.len())];
                s.follow_target = None;
            }
        }
        self.end_step(s, feedback, reward, terminated)
    }

    /// The start of every step (refused on a finished episode): the clock
    /// advances; whether robot and user shared a room before the action.
    fn begin_step(s: &mut EnvState) -> bool {
        assert!(!s.done, "step called on a finished episode; reset first");
        s.t += 1;
        s.robot == s.user
    }

    /// A goto toward `r` (not the robot's room): the robot reaches the next
    /// room on the shortest path with `p_nav_success`. The next room, moved
    /// to or not.
    fn navigate(&self, s: &mut EnvState, r: RoomId) -> RoomId {
        let next = self.domain.houses[s.house.index()].next_hop(s.robot, r);
        if self.p_nav_success.sample(&mut s.rng) {
            s.robot = next;
        }
        next
    }

    /// A report's reward: the share of the requirements delivered.
    fn report_reward(s: &EnvState) -> f32 {
        s.delivered.count_ones() as f32 / s.required.count_ones() as f32
    }

    /// The end of every step: proximity, truncation at `max_steps`, the
    /// observation.
    fn end_step(
        &self,
        s: &mut EnvState,
        feedback: Feedback,
        reward: f32,
        terminated: bool,
    ) -> Step {
        if s.robot == s.user {
            s.together_steps += 1;
        }
        let truncated = !terminated && s.t >= self.config.max_steps;
        s.done = terminated || truncated;
        s.reported = terminated;
        Step {
            observation: s.observation(feedback),
            reward,
            terminated,
            truncated,
        }
    }

    /// Starts the episode of `seed` as [`Sim::reset`] does, in `house`
    /// instead of the drawn one (the requirements and the user's start room
    /// do not depend on the house: the same draws).
    pub fn reset_in_house(&self, state: &mut EnvState, seed: u64, house: HouseId) -> Observation {
        let first = self.reset(state, seed);
        state.house = house;
        first
    }

    /// One step of ENV_SPEC §4 with a person as the user (`learner play`):
    /// the robot acts and moves as in [`Sim::step`] (a goto succeeds with
    /// `p_nav_success`), but hearing, feedback and the user's moves are the
    /// person's `reply` — an inform is heard when the person, in the robot's
    /// room, answers it (a heard requirement joins D), and the person ends
    /// the step where they chose. Reward, report and truncation as in
    /// [`Sim::step`]. Panics if the episode is already over.
    pub fn step_person(&self, s: &mut EnvState, action: Action, reply: PersonReply) -> Step {
        let co = Self::begin_step(s);
        let mut feedback = Feedback::None;
        let mut reward = STEP_COST;
        let mut terminated = false;
        match action {
            Action::Inform(e) => {
                if co && reply.feedback != Feedback::None {
                    if s.required & bit(e) != 0 {
                        s.delivered |= bit(e);
                    }
                    feedback = reply.feedback;
                }
            }
            Action::Goto(r) if r != s.robot => {
                self.navigate(s, r);
            }
            Action::Report => {
                terminated = true;
                reward = Self::report_reward(s);
            }
            Action::Guidance(_) | Action::Goto(_) | Action::Stay => {}
        }
        if !terminated {
            s.user = match reply.user_move {
                PersonMove::Stay => s.user,
                PersonMove::Follow if co => s.robot,
                PersonMove::Follow => s.user,
                PersonMove::Goto(r) => r,
            };
        }
        s.follow_target = None;
        self.end_step(s, feedback, reward, terminated)
    }
}

/// What a person playing the user did after the robot's action
/// ([`Sim::step_person`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PersonReply {
    /// Their answer to an inform they heard (`None`: no answer, not heard).
    pub feedback: Feedback,
    /// Where they went.
    pub user_move: PersonMove,
}

/// A person's move after the robot's action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PersonMove {
    /// Stay where they are.
    Stay,
    /// Go where the robot is now (only from the robot's room; otherwise
    /// they stay).
    Follow,
    /// Walk to a room.
    Goto(RoomId),
}

impl EnvState {
    fn observation(&self, feedback: Feedback) -> Observation {
        Observation {
            robot_room: self.robot,
            user_present: self.robot == self.user,
            feedback,
            t: self.t,
        }
    }

    /// The episode's house.
    pub fn house(&self) -> HouseId {
        self.house
    }

    /// The robot's room.
    pub fn robot_room(&self) -> RoomId {
        self.robot
    }

    /// The user's room (hidden from the robot when apart).
    pub fn user_room(&self) -> RoomId {
        self.user
    }

    /// Where the user was asked to come, if anywhere.
    pub fn follow_target(&self) -> Option<RoomId> {
        self.follow_target
    }

    /// Q, the required entities, ascending.
    pub fn requirements(&self) -> impl Iterator<Item = EntityId> + '_ {
        (0..64)
            .filter(|i| self.required & (1u64 << i) != 0)
            .map(EntityId::from_index)
    }

    /// The required value index of an entity of Q.
    pub fn required_value(&self, e: EntityId) -> Option<u8> {
        (self.required & bit(e) != 0).then(|| self.required_value[e.index()])
    }

    /// Whether entity e is in D, the delivered requirements.
    pub fn is_delivered(&self, e: EntityId) -> bool {
        self.delivered & bit(e) != 0
    }

    /// |D| and |Q|.
    pub fn delivered_count(&self) -> (u32, u32) {
        (self.delivered.count_ones(), self.required.count_ones())
    }

    /// The step counter t.
    pub fn t(&self) -> u32 {
        self.t
    }

    /// The episode is over.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The episode ended by a report (it is over and not truncated).
    pub fn reported(&self) -> bool {
        self.reported
    }

    /// Whether the episode so far satisfies D = Q.
    pub fn all_delivered(&self) -> bool {
        self.delivered == self.required
    }

    /// Metrics of the episode so far; final once it is done.
    pub fn stats(&self) -> EpisodeStats {
        EpisodeStats {
            success: self.reported && self.all_delivered(),
            length: self.t,
            proximity_rate: if self.t == 0 {
                0.0
            } else {
                f64::from(self.together_steps) / f64::from(self.t)
            },
        }
    }

    /// Test support: places robot, user and follow target by hand.
    #[doc(hidden)]
    pub fn set_positions(&mut self, robot: RoomId, user: RoomId, follow_target: Option<RoomId>) {
        self.robot = robot;
        self.user = user;
        self.follow_target = follow_target;
    }

    /// Test support: sets the house and the requirements (entity, value index).
    #[doc(hidden)]
    pub fn set_task(&mut self, house: HouseId, requirements: &[(EntityId, u8)]) {
        self.house = house;
        self.required = 0;
        self.delivered = 0;
        for &(e, v) in requirements {
            self.required |= bit(e);
            self.required_value[e.index()] = v;
        }
    }
}
