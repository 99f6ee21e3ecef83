//! The planner and the rule-based baselines of ENV_SPEC §7, and a uniform
//! random policy.
//!
//! Every policy here sees only what the robot sees: the observation and the
//! tracker (never the user's room when apart, Q or D).

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::env::act::{Action, ActionSpace};
use crate::env::domain::Domain;
use crate::env::ids::{EntityId, RoomId};
use crate::env::sim::Observation;
use crate::env::tracker::Tracker;

/// Brings the robot to a room: `guidance r` once, then `goto r` until the
/// robot is there, giving up after `2N + 2` gotos. Never looks at
/// `user_present`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Planner {
    target: RoomId,
    guided: bool,
    gotos: usize,
    max_gotos: usize,
}

impl Planner {
    /// A planner toward `target` in a domain of `num_rooms` rooms.
    pub fn new(target: RoomId, num_rooms: usize) -> Planner {
        Planner {
            target,
            guided: false,
            gotos: 0,
            max_gotos: 2 * num_rooms + 2,
        }
    }

    /// The room it brings the robot to.
    pub fn target(&self) -> RoomId {
        self.target
    }

    /// The next action, or `None` once the robot is in the target room or
    /// the planner has given up.
    pub fn next(&mut self, robot_room: RoomId) -> Option<Action> {
        if robot_room == self.target || self.gotos >= self.max_gotos {
            return None;
        }
        if !self.guided {
            self.guided = true;
            return Some(Action::Guidance(self.target));
        }
        self.gotos += 1;
        Some(Action::Goto(self.target))
    }
}

/// Which RD+P variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RdVariant {
    /// RD+P (episode length): each entity informed once.
    EpisodeLength,
    /// RD+P (success rate): each entity informed until answered, at most
    /// `rd_max_repeats` times in a row.
    SuccessRate,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Travel(Planner),
    /// Informing the visited room's entities: the next one (offset in the
    /// room) and how often it has been informed in a row.
    Inform {
        next: usize,
        repeats: u32,
    },
}

/// The rule-based dialog system with the planner, RD+P (ENV_SPEC §7).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RdPolicy {
    variant: RdVariant,
    num_requirements: usize,
    max_repeats: u32,
    num_rooms: usize,
    room_entities: Vec<std::ops::Range<usize>>,
    /// The visiting order: the robot's room, then the others in `rooms` order.
    order: Vec<RoomId>,
    visit: usize,
    phase: Phase,
}

impl RdPolicy {
    /// An RD+P policy for a domain; `num_requirements` and `max_repeats` are
    /// the config's `num_requirements` and `rd_max_repeats`.
    pub fn new(
        variant: RdVariant,
        domain: &Domain,
        num_requirements: usize,
        max_repeats: u32,
    ) -> RdPolicy {
        let entrance = domain.entrance;
        let mut policy = RdPolicy {
            variant,
            num_requirements,
            max_repeats,
            num_rooms: domain.num_rooms(),
            room_entities: domain.room_entities.clone(),
            order: Vec::with_capacity(domain.num_rooms()),
            visit: 0,
            phase: Phase::Travel(Planner::new(entrance, domain.num_rooms())),
        };
        policy.reset(entrance);
        policy
    }

    /// Starts a new episode with the robot in `robot_room`.
    pub fn reset(&mut self, robot_room: RoomId) {
        self.order.clear();
        self.order.push(robot_room);
        self.order.extend(
            (0..self.num_rooms)
                .map(RoomId::from_index)
                .filter(|r| *r != robot_room),
        );
        self.visit = 0;
        self.phase = Phase::Travel(Planner::new(robot_room, self.num_rooms));
    }

    /// The next action given what the robot observes and the tracker.
    pub fn act(&mut self, obs: &Observation, tracker: &Tracker) -> Action {
        if tracker.answered() >= self.num_requirements {
            return Action::Report;
        }
        loop {
            let Some(&room) = self.order.get(self.visit) else {
                return Action::Report;
            };
            match &mut self.phase {
                Phase::Travel(planner) => match planner.next(obs.robot_room) {
                    Some(action) => return action,
                    None => {
                        self.phase = Phase::Inform {
                            next: 0,
                            repeats: 0,
                        }
                    }
                },
                Phase::Inform { next, repeats } => {
                    let entities = self.room_entities[room.index()].clone();
                    let Some(e) = entities.clone().nth(*next).map(EntityId::from_index) else {
                        self.visit += 1;
                        if let Some(&room) = self.order.get(self.visit) {
                            self.phase = Phase::Travel(Planner::new(room, self.num_rooms));
                        }
                        continue;
                    };
                    let again = match self.variant {
                        RdVariant::EpisodeLength => *repeats == 0,
                        RdVariant::SuccessRate => {
                            *repeats == 0
                                || (!tracker.state(e).is_answered() && *repeats < self.max_repeats)
                        }
                    };
                    if again {
                        *repeats += 1;
                        return Action::Inform(e);
                    }
                    *next += 1;
                    *repeats = 0;
                }
            }
        }
    }
}

/// Uniformly random actions from its own generator.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RandomPolicy {
    actions: ActionSpace,
    rng: Xoshiro256PlusPlus,
}

impl RandomPolicy {
    /// A random policy over `actions`, seeded.
    pub fn new(actions: ActionSpace, seed: u64) -> RandomPolicy {
        RandomPolicy {
            actions,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
        }
    }

    /// Reseeds for a new episode.
    pub fn reset(&mut self, seed: u64) {
        self.rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    }

    /// A uniformly drawn action.
    pub fn act(&mut self) -> Action {
        let i = self.rng.random_range(0..self.actions.len());
        self.actions.decode(i).expect("index below A")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::act::Feedback;

    fn obs(room: u8) -> Observation {
        Observation {
            robot_room: RoomId(room),
            user_present: false,
            feedback: Feedback::None,
            t: 0,
        }
    }

    #[test]
    fn planner_guides_once_then_goes_and_gives_up() {
        let mut p = Planner::new(RoomId(2), 3);
        assert_eq!(p.next(RoomId(0)), Some(Action::Guidance(RoomId(2))));
        for _ in 0..8 {
            assert_eq!(p.next(RoomId(0)), Some(Action::Goto(RoomId(2))));
        }
        assert_eq!(p.next(RoomId(0)), None, "gives up after 2N + 2 = 8 gotos");
        let mut p = Planner::new(RoomId(2), 3);
        p.next(RoomId(0));
        assert_eq!(p.next(RoomId(2)), None, "arrived");
        let mut p = Planner::new(RoomId(1), 3);
        assert_eq!(p.next(RoomId(1)), None, "already there: no guidance");
    }

    #[test]
    fn rd_el_informs_each_entity_once_room_by_room() {
        let d = Domain::paper();
        let mut p = RdPolicy::new(RdVariant::EpisodeLength, &d, 3, 2);
        let t = Tracker::new(12);
        let mut acts = Vec::new();
        for _ in 0..4 {
            acts.push(p.act(&obs(0), &t));
        }
        assert_eq!(
            acts,
            (0..4)
                .map(|e| Action::Inform(EntityId(e)))
                .collect::<Vec<_>>()
        );
        assert_eq!(p.act(&obs(0), &t), Action::Guidance(RoomId(1)));
        assert_eq!(p.act(&obs(0), &t), Action::Goto(RoomId(1)));
        assert_eq!(p.act(&obs(1), &t), Action::Inform(EntityId(4)));
    }

    #[test]
    fn rd_sr_repeats_until_answered_or_max() {
        let d = Domain::paper();
        let mut p = RdPolicy::new(RdVariant::SuccessRate, &d, 3, 2);
        let mut t = Tracker::new(12);
        assert_eq!(p.act(&obs(0), &t), Action::Inform(EntityId(0)));
        t.update(Action::Inform(EntityId(0)), Feedback::None);
        assert_eq!(
            p.act(&obs(0), &t),
            Action::Inform(EntityId(0)),
            "again: not answered"
        );
        t.update(Action::Inform(EntityId(0)), Feedback::None);
        assert_eq!(
            p.act(&obs(0), &t),
            Action::Inform(EntityId(1)),
            "two in a row: move on"
        );
        t.update(Action::Inform(EntityId(1)), Feedback::Positive);
        assert_eq!(
            p.act(&obs(0), &t),
            Action::Inform(EntityId(2)),
            "answered: move on"
        );
    }

    #[test]
    fn rd_reports_once_enough_answers_or_after_the_last_room() {
        let d = Domain::paper();
        let mut p = RdPolicy::new(RdVariant::EpisodeLength, &d, 2, 2);
        let mut t = Tracker::new(12);
        t.update(Action::Inform(EntityId(0)), Feedback::Positive);
        assert_ne!(p.act(&obs(0), &t), Action::Report);
        t.update(Action::Inform(EntityId(1)), Feedback::Negative);
        assert_eq!(p.act(&obs(0), &t), Action::Report);

        let mut p = RdPolicy::new(RdVariant::EpisodeLength, &d, 3, 2);
        let t = Tracker::new(12);
        let mut room = 0;
        let mut informs = 0;
        loop {
            match p.act(&obs(room), &t) {
                Action::Report => break,
                Action::Goto(r) => room = r.0,
                Action::Inform(_) => informs += 1,
                _ => {}
            }
        }
        assert_eq!(informs, 12);
    }

    #[test]
    fn rd_visits_own_room_first_then_the_rest_in_order() {
        let d = Domain::paper();
        let mut p = RdPolicy::new(RdVariant::EpisodeLength, &d, 3, 2);
        p.reset(RoomId(1));
        let t = Tracker::new(12);
        assert_eq!(p.act(&obs(1), &t), Action::Inform(EntityId(4)));
        for _ in 0..3 {
            p.act(&obs(1), &t);
        }
        assert_eq!(p.act(&obs(1), &t), Action::Guidance(RoomId(0)));
    }
}
