//! DP+P's dialog decisions (ENV_SPEC §7): the policy chooses among E informs
//! and report, and an inform about another room than the robot's is carried
//! out by the planner first (guidance, then gotos, then the inform).
//!
//! One [`DialogMacro`] is the rule for training (`EnvBatch::step_dialog`) and
//! for evaluation (the learned DP+P agent), so the two cannot drift apart.

use crate::env::act::Action;
use crate::env::baselines::Planner;
use crate::env::domain::Domain;
use crate::env::ids::{EntityId, RoomId};
use crate::env::sim::Step;

/// One dialog decision being carried out: the planner toward the room of the
/// informed entity (none for a report), then the decision's act.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DialogMacro {
    target: Action,
    planner: Option<Planner>,
}

impl DialogMacro {
    /// The macro of decision `d`: `inform e` for d = e < E, `report` for
    /// d = E; `None` for d > E.
    pub fn new(domain: &Domain, d: usize) -> Option<DialogMacro> {
        let e = domain.num_entities();
        let target = match d {
            d if d < e => Action::Inform(EntityId::from_index(d)),
            d if d == e => Action::Report,
            _ => return None,
        };
        let planner = match target {
            Action::Inform(x) => Some(Planner::new(domain.entity_room(x), domain.num_rooms())),
            _ => None,
        };
        Some(DialogMacro { target, planner })
    }

    /// The decision's act: the inform or the report.
    pub fn target(&self) -> Action {
        self.target
    }

    /// The next environment action with the robot in `robot_room`, and
    /// whether it completes the macro (it is the decision's act; the planner
    /// has arrived or given up).
    pub fn next(&mut self, robot_room: RoomId) -> (Action, bool) {
        match self.planner.as_mut().and_then(|p| p.next(robot_room)) {
            Some(step) => (step, false),
            None => (self.target, true),
        }
    }

    /// Carries the decision out with the robot starting in `robot_room`:
    /// `step` takes one environment action and returns the step and the
    /// robot's room after it. Stops when the macro completes or the episode
    /// ends; returns the summed reward, the last step and how many
    /// environment steps it took.
    pub fn carry_out(
        mut self,
        mut robot_room: RoomId,
        mut step: impl FnMut(Action) -> (Step, RoomId),
    ) -> (f32, Step, u64) {
        let mut reward = 0.0;
        let mut steps = 0;
        loop {
            let (action, last) = self.next(robot_room);
            let (s, room) = step(action);
            steps += 1;
            reward += s.reward;
            robot_room = room;
            if s.done() || last {
                return (reward, s, steps);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_inform_elsewhere_guides_then_goes_then_informs() {
        let d = Domain::paper();
        // Entity 4 is the first slot of the second room (4 slots a room).
        let e = EntityId(4);
        let room = d.entity_room(e);
        let mut m = DialogMacro::new(&d, 4).unwrap();
        assert_eq!(m.target(), Action::Inform(e));
        assert_eq!(m.next(d.entrance), (Action::Guidance(room), false));
        assert_eq!(m.next(d.entrance), (Action::Goto(room), false));
        assert_eq!(m.next(room), (Action::Inform(e), true));
    }

    #[test]
    fn report_and_a_local_inform_act_at_once_and_out_of_range_is_none() {
        let d = Domain::paper();
        let e = d.num_entities();
        let mut report = DialogMacro::new(&d, e).unwrap();
        assert_eq!(report.next(d.entrance), (Action::Report, true));
        let here = (0..e)
            .find(|&x| d.entity_room(EntityId::from_index(x)) == d.entrance)
            .unwrap();
        let mut local = DialogMacro::new(&d, here).unwrap();
        assert_eq!(
            local.next(d.entrance),
            (Action::Inform(EntityId::from_index(here)), true)
        );
        assert!(DialogMacro::new(&d, e + 1).is_none());
    }
}
