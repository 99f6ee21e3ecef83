//! Robot actions and user responses as closed enums, their index order
//! (ENV_SPEC §3), and their rendering in the paper's
//! `intent-domain-slot-value` act format.

use std::fmt;

use crate::env::domain::Domain;
use crate::env::ids::{EntityId, HouseId, RoomId};

/// One robot action (ENV_SPEC §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Action {
    /// Tell the user the house's value of an entity.
    Inform(EntityId),
    /// Ask the user to walk together to a room.
    Guidance(RoomId),
    /// Move one hop toward a room.
    Goto(RoomId),
    /// Do nothing this turn.
    Stay,
    /// End the task.
    Report,
}

/// The action index space of a domain: A = E + 2N + 2 (ENV_SPEC §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActionSpace {
    /// E, the number of entities.
    pub num_entities: usize,
    /// N, the number of rooms.
    pub num_rooms: usize,
}

impl ActionSpace {
    /// The action space of a domain.
    pub fn of(domain: &Domain) -> ActionSpace {
        ActionSpace {
            num_entities: domain.num_entities(),
            num_rooms: domain.num_rooms(),
        }
    }

    /// A, the number of actions.
    #[inline]
    pub fn len(self) -> usize {
        self.num_entities + 2 * self.num_rooms + 2
    }

    /// Never: every domain has at least `stay` and `report`.
    pub fn is_empty(self) -> bool {
        false
    }

    /// The action at `index`, or `None` when `index >= A`.
    #[inline]
    pub fn decode(self, index: usize) -> Option<Action> {
        let (e, n) = (self.num_entities, self.num_rooms);
        Some(match index {
            i if i < e => Action::Inform(EntityId::from_index(i)),
            i if i < e + n => Action::Guidance(RoomId::from_index(i - e)),
            i if i < e + 2 * n => Action::Goto(RoomId::from_index(i - e - n)),
            i if i == e + 2 * n => Action::Stay,
            i if i == e + 2 * n + 1 => Action::Report,
            _ => return None,
        })
    }

    /// The index of an action.
    #[inline]
    pub fn encode(self, action: Action) -> usize {
        let (e, n) = (self.num_entities, self.num_rooms);
        match action {
            Action::Inform(x) => x.index(),
            Action::Guidance(r) => e + r.index(),
            Action::Goto(r) => e + n + r.index(),
            Action::Stay => e + 2 * n,
            Action::Report => e + 2 * n + 1,
        }
    }
}

/// The user's verbal answer to one step, as the robot observes it (ENV_SPEC §5).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
pub enum Feedback {
    /// No answer.
    #[default]
    None,
    /// The informed value meets the requirement (maybe flipped by noise).
    Positive,
    /// The informed value does not meet it (maybe flipped by noise).
    Negative,
}

impl Feedback {
    /// Index in the feedback one-hot block: none, positive, negative.
    #[inline]
    pub fn index(self) -> usize {
        match self {
            Feedback::None => 0,
            Feedback::Positive => 1,
            Feedback::Negative => 2,
        }
    }

    /// Its name: `none`, `positive` or `negative`.
    pub fn name(self) -> &'static str {
        match self {
            Feedback::None => "none",
            Feedback::Positive => "positive",
            Feedback::Negative => "negative",
        }
    }
}

/// How the user moved on one step (the paper's user navigation acts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum UserMove {
    /// Stayed in a room.
    Stay(RoomId),
    /// Walked to a room.
    Goto(RoomId),
}

/// One act in the paper's `intent-domain-slot-value` format, with the names
/// resolved; displays as e.g. `inform-kitchen-view-open`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Act<'a> {
    /// The intent: `inform`, `guidance`, `goto`, `stay`, `report`,
    /// `positive`, `negative` or `none`.
    pub intent: &'static str,
    /// The room, if the act names one.
    pub domain: Option<&'a str>,
    /// The slot, if the act names one.
    pub slot: Option<&'a str>,
    /// The value, if the act names one.
    pub value: Option<&'a str>,
}

impl fmt::Display for Act<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let part = |p: Option<&str>| p.unwrap_or("none").to_owned();
        write!(
            f,
            "{}-{}-{}-{}",
            self.intent,
            part(self.domain),
            part(self.slot),
            part(self.value)
        )
    }
}

impl Action {
    /// This action as a dialog act in house `house` (an inform carries the
    /// house's own value).
    pub fn act(self, domain: &Domain, house: HouseId) -> Act<'_> {
        let room = |r: RoomId| Some(domain.room_name(r));
        match self {
            Action::Inform(e) => entity_act("inform", domain, house, e),
            Action::Guidance(r) => Act {
                intent: "guidance",
                domain: room(r),
                slot: None,
                value: None,
            },
            Action::Goto(r) => Act {
                intent: "goto",
                domain: room(r),
                slot: None,
                value: None,
            },
            Action::Stay => Act {
                intent: "stay",
                domain: None,
                slot: None,
                value: None,
            },
            Action::Report => Act {
                intent: "report",
                domain: None,
                slot: None,
                value: None,
            },
        }
    }
}

fn entity_act<'a>(
    intent: &'static str,
    domain: &'a Domain,
    house: HouseId,
    e: EntityId,
) -> Act<'a> {
    let entity = &domain.entities[e.index()];
    Act {
        intent,
        domain: Some(domain.room_name(entity.room)),
        slot: Some(&entity.slot),
        value: Some(domain.value_name(house, e)),
    }
}

/// The user's dialog act after `action` drew `feedback`: `positive-…` or
/// `negative-…` naming the informed entity and value, else `none-…`.
pub fn feedback_act<'a>(
    domain: &'a Domain,
    house: HouseId,
    action: Action,
    feedback: Feedback,
) -> Act<'a> {
    match (action, feedback) {
        (Action::Inform(e), Feedback::Positive) => entity_act("positive", domain, house, e),
        (Action::Inform(e), Feedback::Negative) => entity_act("negative", domain, house, e),
        _ => Act {
            intent: "none",
            domain: None,
            slot: None,
            value: None,
        },
    }
}

impl UserMove {
    /// This move as a navigation act: `stay-<room>-none-none` or `goto-<room>-none-none`.
    pub fn act(self, domain: &Domain) -> Act<'_> {
        match self {
            UserMove::Stay(r) => Act {
                intent: "stay",
                domain: Some(domain.room_name(r)),
                slot: None,
                value: None,
            },
            UserMove::Goto(r) => Act {
                intent: "goto",
                domain: Some(domain.room_name(r)),
                slot: None,
                value: None,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn index_order_is_the_specs() {
        let d = Domain::paper();
        let space = ActionSpace::of(&d);
        assert_eq!(space.len(), 20);
        assert_eq!(space.decode(0), Some(Action::Inform(EntityId(0))));
        assert_eq!(space.decode(12), Some(Action::Guidance(RoomId(0))));
        assert_eq!(space.decode(15), Some(Action::Goto(RoomId(0))));
        assert_eq!(space.decode(18), Some(Action::Stay));
        assert_eq!(space.decode(19), Some(Action::Report));
        assert_eq!(space.decode(20), None);
        for i in 0..space.len() {
            assert_eq!(space.encode(space.decode(i).unwrap()), i);
        }
    }

    #[test]
    fn acts_print_in_the_papers_format() {
        let d = Domain::paper();
        let h = HouseId(0);
        let kitchen = RoomId(1);
        let view = EntityId::from_index(d.room_entities[1].start);
        let value = d.value_name(h, view).to_owned();
        assert_eq!(
            Action::Inform(view).act(&d, h).to_string(),
            format!("inform-kitchen-view-{value}")
        );
        assert_eq!(
            Action::Guidance(kitchen).act(&d, h).to_string(),
            "guidance-kitchen-none-none"
        );
        assert_eq!(
            Action::Goto(kitchen).act(&d, h).to_string(),
            "goto-kitchen-none-none"
        );
        assert_eq!(Action::Stay.act(&d, h).to_string(), "stay-none-none-none");
        assert_eq!(
            Action::Report.act(&d, h).to_string(),
            "report-none-none-none"
        );
        assert_eq!(
            feedback_act(&d, h, Action::Inform(view), Feedback::Positive).to_string(),
            format!("positive-kitchen-view-{value}")
        );
        assert_eq!(
            feedback_act(&d, h, Action::Stay, Feedback::None).to_string(),
            "none-none-none-none"
        );
        assert_eq!(
            UserMove::Stay(kitchen).act(&d).to_string(),
            "stay-kitchen-none-none"
        );
    }
}
