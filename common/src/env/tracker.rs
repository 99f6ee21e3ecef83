//! The dialog state tracker (ENV_SPEC §6): per entity, what the dialog so far
//! says about it.

use crate::env::act::{Action, Feedback};
use crate::env::ids::EntityId;

/// What the tracker holds for one entity.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
pub enum EntityState {
    /// Never informed.
    #[default]
    Unknown,
    /// Informed, no feedback yet.
    Informed,
    /// The latest feedback on it was positive.
    Positive,
    /// The latest feedback on it was negative.
    Negative,
}

impl EntityState {
    /// Index in the tracker's one-hot block: unknown, informed, positive, negative.
    #[inline]
    pub fn index(self) -> usize {
        match self {
            EntityState::Unknown => 0,
            EntityState::Informed => 1,
            EntityState::Positive => 2,
            EntityState::Negative => 3,
        }
    }

    /// Positive or negative: the user answered about it.
    #[inline]
    pub fn is_answered(self) -> bool {
        matches!(self, EntityState::Positive | EntityState::Negative)
    }
}

/// The tracker of one episode.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Tracker {
    states: Vec<EntityState>,
    answered: usize,
}

impl Tracker {
    /// All entities unknown.
    pub fn new(num_entities: usize) -> Tracker {
        Tracker {
            states: vec![EntityState::Unknown; num_entities],
            answered: 0,
        }
    }

    /// Back to all unknown, for a new episode.
    pub fn reset(&mut self) {
        self.states.fill(EntityState::Unknown);
        self.answered = 0;
    }

    /// Takes in one step: after an inform with positive or negative feedback
    /// the entity takes that state (the latest wins); after an inform with no
    /// feedback an unknown entity becomes informed. Other actions change
    /// nothing.
    #[inline]
    pub fn update(&mut self, action: Action, feedback: Feedback) {
        let Action::Inform(e) = action else { return };
        let slot = &mut self.states[e.index()];
        let was_answered = slot.is_answered();
        *slot = match (feedback, *slot) {
            (Feedback::Positive, _) => EntityState::Positive,
            (Feedback::Negative, _) => EntityState::Negative,
            (Feedback::None, EntityState::Unknown) => EntityState::Informed,
            (Feedback::None, other) => other,
        };
        self.answered += usize::from(slot.is_answered()) - usize::from(was_answered);
    }

    /// One entity's state.
    #[inline]
    pub fn state(&self, e: EntityId) -> EntityState {
        self.states[e.index()]
    }

    /// Every entity's state, by entity index.
    #[inline]
    pub fn states(&self) -> &[EntityState] {
        &self.states
    }

    /// How many entities are positive or negative.
    #[inline]
    pub fn answered(&self) -> usize {
        self.answered
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules_of_section_6() {
        let mut t = Tracker::new(3);
        let e = EntityId(1);
        t.update(Action::Inform(e), Feedback::None);
        assert_eq!(t.state(e), EntityState::Informed);
        t.update(Action::Inform(e), Feedback::Positive);
        assert_eq!(t.state(e), EntityState::Positive);
        assert_eq!(t.answered(), 1);
        t.update(Action::Inform(e), Feedback::None);
        assert_eq!(
            t.state(e),
            EntityState::Positive,
            "no feedback keeps an answer"
        );
        t.update(Action::Inform(e), Feedback::Negative);
        assert_eq!(t.state(e), EntityState::Negative, "the latest wins");
        assert_eq!(t.answered(), 1);
        t.update(Action::Stay, Feedback::None);
        t.update(Action::Inform(EntityId(0)), Feedback::Negative);
        assert_eq!(
            t.state(EntityId(0)),
            EntityState::Negative,
            "unknown straight to an answer"
        );
        assert_eq!(t.state(EntityId(2)), EntityState::Unknown);
        assert_eq!(t.answered(), 2);
        t.reset();
        assert_eq!(t.answered(), 0);
        assert!(t.states().iter().all(|s| *s == EntityState::Unknown));
    }
}
