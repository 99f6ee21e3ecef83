//! The two policy inputs of ENV_SPEC §6: the joint input and the DP+P input,
//! as a layout of blocks written into a caller's `f32` slice.
//!
//! Joint: robot room one-hot (N) | user_present (1) | user room one-hot, zero
//! when apart (N) | tracker one-hot (4E) | feedback one-hot (3) | previous
//! action one-hot (A, zero at t = 0) | t / max_steps (1). DP+P: the same
//! without `user_present` and the user-room block.

use crate::env::act::{Action, ActionSpace, Feedback};
use crate::env::ids::{EntityId, RoomId};
use crate::env::sim::{Observation, Sim};
use crate::env::tracker::{EntityState, Tracker};

/// Which policy input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum InputKind {
    /// The Joint Policy's input, with the user's presence and room.
    Joint,
    /// The DP+P input: no user location.
    DpP,
}

/// Offsets of each block for one domain and input kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputLayout {
    /// Which input this is.
    pub kind: InputKind,
    /// Total floats.
    pub dim: usize,
    robot: usize,
    /// `user_present` then the user-room block; `None` for DP+P.
    user: Option<usize>,
    tracker: usize,
    feedback: usize,
    prev_action: usize,
    time: usize,
    actions: ActionSpace,
    /// The config's `max_steps`, which scales the time feature.
    max_steps: u32,
}

/// What one index of a policy input stands for (ENV_SPEC §6): the index is
/// 1 when this holds (0 otherwise), except [`InputFeature::Time`], which is
/// `t / max_steps`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputFeature {
    /// The robot is in this room.
    RobotRoom(RoomId),
    /// The user is in the robot's room (joint input only).
    UserPresent,
    /// The user is in this room, seen with the robot (joint input only).
    UserRoom(RoomId),
    /// The tracker holds this state for the entity.
    Tracker(EntityId, EntityState),
    /// The user's feedback this step.
    Feedback(Feedback),
    /// The previous step's action (none at t = 0).
    PrevAction(Action),
    /// The step counter over `max_steps`.
    Time,
}

/// What a policy of one input kind reads and chooses among on a simulator:
/// the one place where method → input width → action count is derived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunShape {
    /// Which input.
    pub kind: InputKind,
    /// Width of the policy input.
    pub input_dim: usize,
    /// Actions the policy chooses among: all A environment actions for the
    /// joint policy, E informs and report for DP+P.
    pub num_actions: usize,
}

impl RunShape {
    /// The shape of `kind`'s policy on `sim`.
    pub fn new(kind: InputKind, sim: &Sim) -> RunShape {
        RunShape {
            kind,
            input_dim: InputLayout::new(kind, sim.actions(), sim.config().max_steps).dim,
            num_actions: match kind {
                InputKind::Joint => sim.actions().len(),
                InputKind::DpP => sim.domain().num_entities() + 1,
            },
        }
    }
}

impl InputLayout {
    /// The layout for an action space (which fixes E and N) and episodes of
    /// at most `max_steps` steps.
    pub fn new(kind: InputKind, actions: ActionSpace, max_steps: u32) -> InputLayout {
        let (n, e, a) = (actions.num_rooms, actions.num_entities, actions.len());
        let robot = 0;
        let (user, tracker) = match kind {
            InputKind::Joint => (Some(n), n + 1 + n),
            InputKind::DpP => (None, n),
        };
        let feedback = tracker + 4 * e;
        let prev_action = feedback + 3;
        let time = prev_action + a;
        InputLayout {
            kind,
            dim: time + 1,
            robot,
            user,
            tracker,
            feedback,
            prev_action,
            time,
            actions,
            max_steps,
        }
    }

    /// N, the number of rooms of the layout's domain.
    pub fn num_rooms(&self) -> usize {
        self.actions.num_rooms
    }

    /// What index `index` of the input stands for; `None` past the end.
    /// [`InputLayout::encode`] sets exactly the indices whose feature holds.
    pub fn feature(&self, index: usize) -> Option<InputFeature> {
        const STATES: [EntityState; 4] = [
            EntityState::Unknown,
            EntityState::Informed,
            EntityState::Positive,
            EntityState::Negative,
        ];
        const FEEDBACK: [Feedback; 3] = [Feedback::None, Feedback::Positive, Feedback::Negative];
        let n = self.actions.num_rooms;
        let i = index;
        Some(match self.user {
            _ if i < self.robot + n => InputFeature::RobotRoom(RoomId::from_index(i)),
            Some(u) if i == u => InputFeature::UserPresent,
            Some(u) if i < u + 1 + n => InputFeature::UserRoom(RoomId::from_index(i - u - 1)),
            _ if i < self.feedback => {
                let k = i - self.tracker;
                InputFeature::Tracker(EntityId::from_index(k / 4), STATES[k % 4])
            }
            _ if i < self.prev_action => InputFeature::Feedback(FEEDBACK[i - self.feedback]),
            _ if i < self.time => {
                InputFeature::PrevAction(self.actions.decode(i - self.prev_action)?)
            }
            _ if i == self.time => InputFeature::Time,
            _ => return None,
        })
    }

    /// The config's `max_steps`, by which [`InputFeature::Time`] divides.
    pub fn max_steps(&self) -> u32 {
        self.max_steps
    }

    /// The action space the layout encodes previous actions of.
    pub fn actions(&self) -> ActionSpace {
        self.actions
    }

    /// Writes the input for one observation into `out` (`out.len() == dim`).
    #[inline]
    pub fn encode(
        &self,
        obs: &Observation,
        tracker: &Tracker,
        prev_action: Option<Action>,
        out: &mut [f32],
    ) {
        debug_assert_eq!(out.len(), self.dim);
        out.fill(0.0);
        let room = obs.robot_room.index();
        out[self.robot + room] = 1.0;
        if let Some(user) = self.user
            && obs.user_present
        {
            out[user] = 1.0;
            out[user + 1 + room] = 1.0;
        }
        for (i, state) in tracker.states().iter().enumerate() {
            out[self.tracker + 4 * i + state.index()] = 1.0;
        }
        out[self.feedback + obs.feedback.index()] = 1.0;
        if let Some(a) = prev_action {
            out[self.prev_action + self.actions.encode(a)] = 1.0;
        }
        out[self.time] = obs.t as f32 / self.max_steps as f32;
    }

    /// Brings `out`, the input for `before` (with the previous action
    /// `before_action`), up to date after one step that took `action` and
    /// observed `after`, touching only the blocks a step can change. Gives
    /// the same floats as [`InputLayout::encode`] of the new state.
    #[inline]
    pub fn update(
        &self,
        before: &Observation,
        before_action: Option<Action>,
        action: Action,
        after: &Observation,
        tracker: &Tracker,
        out: &mut [f32],
    ) {
        debug_assert_eq!(out.len(), self.dim);
        out[self.robot + before.robot_room.index()] = 0.0;
        out[self.robot + after.robot_room.index()] = 1.0;
        if let Some(user) = self.user {
            if before.user_present {
                out[user] = 0.0;
                out[user + 1 + before.robot_room.index()] = 0.0;
            }
            if after.user_present {
                out[user] = 1.0;
                out[user + 1 + after.robot_room.index()] = 1.0;
            }
        }
        if let Action::Inform(e) = action {
            let block = &mut out[self.tracker + 4 * e.index()..self.tracker + 4 * e.index() + 4];
            block.fill(0.0);
            block[tracker.state(e).index()] = 1.0;
        }
        out[self.feedback + before.feedback.index()] = 0.0;
        out[self.feedback + after.feedback.index()] = 1.0;
        if let Some(a) = before_action {
            out[self.prev_action + self.actions.encode(a)] = 0.0;
        }
        out[self.prev_action + self.actions.encode(action)] = 1.0;
        out[self.time] = after.t as f32 / self.max_steps as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::act::Feedback;
    use crate::env::ids::{EntityId, RoomId};

    fn space() -> ActionSpace {
        ActionSpace {
            num_entities: 12,
            num_rooms: 3,
        }
    }

    #[test]
    fn dims_are_the_papers() {
        assert_eq!(InputLayout::new(InputKind::Joint, space(), 50).dim, 79);
        assert_eq!(InputLayout::new(InputKind::DpP, space(), 50).dim, 75);
    }

    #[test]
    fn joint_blocks_are_where_the_spec_puts_them() {
        let layout = InputLayout::new(InputKind::Joint, space(), 50);
        let mut tracker = Tracker::new(12);
        tracker.update(Action::Inform(EntityId(2)), Feedback::Positive);
        tracker.update(Action::Inform(EntityId(5)), Feedback::None);
        let obs = Observation {
            robot_room: RoomId(1),
            user_present: true,
            feedback: Feedback::Negative,
            t: 10,
        };
        let mut out = vec![f32::NAN; 79];
        layout.encode(&obs, &tracker, Some(Action::Goto(RoomId(2))), &mut out);
        let mut expected = vec![0.0f32; 79];
        expected[1] = 1.0; // robot in room 1
        expected[3] = 1.0; // user present
        expected[4 + 1] = 1.0; // user in room 1
        for e in 0..12 {
            let state = match e {
                2 => 2,
                5 => 1,
                _ => 0,
            };
            expected[7 + 4 * e + state] = 1.0;
        }
        expected[55 + 2] = 1.0; // negative feedback
        expected[58 + 12 + 3 + 2] = 1.0; // goto room 2 = action 17
        expected[78] = 0.2;
        assert_eq!(out, expected);
    }

    #[test]
    fn every_index_is_set_exactly_when_its_feature_holds() {
        for kind in [InputKind::Joint, InputKind::DpP] {
            let layout = InputLayout::new(kind, space(), 50);
            assert!(layout.feature(layout.dim).is_none());
            let mut tracker = Tracker::new(12);
            tracker.update(Action::Inform(EntityId(3)), Feedback::Positive);
            tracker.update(Action::Inform(EntityId(9)), Feedback::None);
            for (room, present, feedback, prev) in [
                (0, true, Feedback::None, None),
                (2, true, Feedback::Negative, Some(Action::Report)),
                (
                    1,
                    false,
                    Feedback::Positive,
                    Some(Action::Inform(EntityId(9))),
                ),
            ] {
                let obs = Observation {
                    robot_room: RoomId(room),
                    user_present: present,
                    feedback,
                    t: 7,
                };
                let mut out = vec![f32::NAN; layout.dim];
                layout.encode(&obs, &tracker, prev, &mut out);
                for (i, x) in out.iter().enumerate() {
                    let f = layout.feature(i).unwrap();
                    let expected = match f {
                        InputFeature::RobotRoom(r) => f32::from(u8::from(r == obs.robot_room)),
                        InputFeature::UserPresent => f32::from(u8::from(present)),
                        InputFeature::UserRoom(r) => {
                            f32::from(u8::from(present && r == obs.robot_room))
                        }
                        InputFeature::Tracker(e, s) => f32::from(u8::from(tracker.state(e) == s)),
                        InputFeature::Feedback(b) => f32::from(u8::from(b == feedback)),
                        InputFeature::PrevAction(a) => f32::from(u8::from(Some(a) == prev)),
                        InputFeature::Time => 7.0 / 50.0,
                    };
                    assert_eq!(*x, expected, "{kind:?} index {i}: {f:?}");
                }
            }
        }
    }

    #[test]
    fn update_equals_a_fresh_encode() {
        let layout = InputLayout::new(InputKind::Joint, space(), 50);
        let mut tracker = Tracker::new(12);
        let before = Observation {
            robot_room: RoomId(0),
            user_present: true,
            feedback: Feedback::Positive,
            t: 3,
        };
        let mut out = vec![0.0; 79];
        layout.encode(&before, &tracker, Some(Action::Stay), &mut out);
        let action = Action::Inform(EntityId(7));
        tracker.update(action, Feedback::Negative);
        let after = Observation {
            robot_room: RoomId(2),
            user_present: false,
            feedback: Feedback::Negative,
            t: 4,
        };
        layout.update(
            &before,
            Some(Action::Stay),
            action,
            &after,
            &tracker,
            &mut out,
        );
        let mut fresh = vec![0.0; 79];
        layout.encode(&after, &tracker, Some(action), &mut fresh);
        assert_eq!(out, fresh);
    }

    #[test]
    fn apart_user_block_is_zero_and_dpp_drops_it() {
        let joint = InputLayout::new(InputKind::Joint, space(), 50);
        let dpp = InputLayout::new(InputKind::DpP, space(), 50);
        let tracker = Tracker::new(12);
        let obs = Observation {
            robot_room: RoomId(0),
            user_present: false,
            feedback: Feedback::None,
            t: 0,
        };
        let mut j = vec![0.0; 79];
        joint.encode(&obs, &tracker, None, &mut j);
        assert!(j[3..7].iter().all(|x| *x == 0.0));
        let mut d = vec![0.0; 75];
        dpp.encode(&obs, &tracker, None, &mut d);
        // DP+P equals the joint input with the user blocks cut out.
        let cut: Vec<f32> = j[..3].iter().chain(&j[7..]).copied().collect();
        assert_eq!(d, cut);
        assert_eq!(
            d.iter().sum::<f32>(),
            1.0 + 12.0 + 1.0,
            "room, 12 unknowns, feedback none; no prev action at t=0"
        );
    }
}
