//! Every rule of ENV_SPEC §4 on hand-built states. Probabilities are set to 0
//! or 1 so each rule's outcome is certain.

use std::sync::Arc;

use dialnav_common::env::act::{Action, Feedback};
use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::domain::Domain;
use dialnav_common::env::ids::{EntityId, HouseId, RoomId};
use dialnav_common::env::sim::{EnvState, STEP_COST, Sim};

const L: RoomId = RoomId(0); // livingroom
const K: RoomId = RoomId(1); // kitchen
const B: RoomId = RoomId(2); // bedroom

/// Every probability certain: hear always, no flips, navigation succeeds,
/// users follow exactly, never wander.
fn certain() -> EnvConfig {
    EnvConfig {
        p_hear_same_room: 1.0,
        p_hear_other_room: 1.0,
        p_feedback_flip: 0.0,
        p_nav_success: 1.0,
        p_user_follow_noise: 0.0,
        p_user_follow_unguided: 0.0,
        p_user_wander: 0.0,
        ..EnvConfig::default()
    }
}

fn sim(config: EnvConfig) -> Sim {
    Sim::new(Arc::new(Domain::paper()), config, "test").unwrap()
}

/// A house whose graph is the path livingroom – kitchen – bedroom.
fn path_house(d: &Domain) -> HouseId {
    let h = d
        .houses
        .iter()
        .position(|h| h.adjacent[0] == vec![K] && h.adjacent[1] == vec![L, B])
        .expect("the paper domain has a livingroom-kitchen-bedroom path house");
    HouseId::from_index(h)
}

/// The first entity of a room.
fn entity_of(d: &Domain, r: RoomId) -> EntityId {
    EntityId::from_index(d.room_entities[r.index()].start)
}

/// A state in the path house with one requirement on `e` that the house
/// meets (or not).
fn state(s: &Sim, e: EntityId, meets: bool, robot: RoomId, user: RoomId) -> EnvState {
    let d = s.domain();
    let h = path_house(d);
    let mut st = s.new_state(1);
    let value = d.house(h).values[e.index()];
    let wanted = if meets { value } else { (value + 1) % 3 };
    st.set_task(h, &[(e, wanted)]);
    st.set_positions(robot, user, None);
    st
}

#[test]
fn inform_heard_in_q_delivers_with_truthful_feedback() {
    let s = sim(certain());
    let e = entity_of(s.domain(), L);
    for (meets, expected) in [(true, Feedback::Positive), (false, Feedback::Negative)] {
        let mut st = state(&s, e, meets, L, L);
        let step = s.step(&mut st, Action::Inform(e));
        assert_eq!(step.observation.feedback, expected);
        assert!(st.is_delivered(e));
        assert_eq!(step.reward, STEP_COST);
    }
}

#[test]
fn feedback_flips_with_p_feedback_flip() {
    let s = sim(EnvConfig {
        p_feedback_flip: 1.0,
        ..certain()
    });
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, L);
    assert_eq!(
        s.step(&mut st, Action::Inform(e)).observation.feedback,
        Feedback::Negative
    );
    assert!(st.is_delivered(e), "a flipped answer still delivers");
}

#[test]
fn inform_when_apart_is_never_heard() {
    let s = sim(certain());
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, K);
    assert_eq!(
        s.step(&mut st, Action::Inform(e)).observation.feedback,
        Feedback::None
    );
    assert!(!st.is_delivered(e));
}

#[test]
fn inform_about_another_room_uses_p_hear_other_room() {
    let s = sim(EnvConfig {
        p_hear_other_room: 0.0,
        ..certain()
    });
    let e = entity_of(s.domain(), B);
    let mut st = state(&s, e, true, L, L);
    assert_eq!(
        s.step(&mut st, Action::Inform(e)).observation.feedback,
        Feedback::None
    );
    assert!(!st.is_delivered(e));
    let s = sim(EnvConfig {
        p_hear_same_room: 0.0,
        ..certain()
    });
    let mut st = state(&s, e, true, L, L);
    assert_eq!(
        s.step(&mut st, Action::Inform(e)).observation.feedback,
        Feedback::Positive
    );
}

#[test]
fn inform_outside_q_gets_no_feedback() {
    let s = sim(certain());
    let d = s.domain();
    let e = entity_of(d, L);
    let other = EntityId(e.0 + 1);
    let mut st = state(&s, e, true, L, L);
    assert_eq!(
        s.step(&mut st, Action::Inform(other)).observation.feedback,
        Feedback::None
    );
    assert!(!st.is_delivered(other) && !st.is_delivered(e));
}

#[test]
fn guidance_sets_follow_target_only_together_and_elsewhere() {
    let s = sim(certain());
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, L);
    s.step(&mut st, Action::Guidance(B));
    assert_eq!(st.follow_target(), Some(B));
    let mut st = state(&s, e, true, L, L);
    s.step(&mut st, Action::Guidance(L));
    assert_eq!(
        st.follow_target(),
        None,
        "guidance to the robot's own room does nothing"
    );
    let mut st = state(&s, e, true, L, K);
    s.step(&mut st, Action::Guidance(B));
    assert_eq!(
        st.follow_target(),
        None,
        "guidance while apart does nothing"
    );
}

#[test]
fn goto_moves_one_hop_along_a_shortest_path() {
    let s = sim(certain());
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, B);
    s.step(&mut st, Action::Goto(B));
    assert_eq!(
        st.robot_room(),
        K,
        "first hop of livingroom -> bedroom on the path"
    );
    assert_eq!(st.user_room(), B, "an apart user stays");
    s.step(&mut st, Action::Goto(B));
    assert_eq!(st.robot_room(), B);
}

#[test]
fn goto_fails_with_p_nav_success() {
    let s = sim(EnvConfig {
        p_nav_success: 0.0,
        ..certain()
    });
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, K);
    s.step(&mut st, Action::Goto(K));
    assert_eq!(st.robot_room(), L);
}

#[test]
fn goto_own_room_moves_nobody_and_is_still_a_goto() {
    let s = sim(EnvConfig {
        p_user_wander: 1.0,
        p_user_follow_unguided: 1.0,
        ..certain()
    });
    let e = entity_of(s.domain(), K);
    let mut st = state(&s, e, true, K, K);
    st.set_positions(K, K, Some(B));
    let step = s.step(&mut st, Action::Goto(K));
    assert_eq!(
        (st.robot_room(), st.user_room()),
        (K, K),
        "nothing happens, and no wandering after a goto"
    );
    assert_eq!(
        st.follow_target(),
        Some(B),
        "nothing happens: the follow target stays"
    );
    assert_eq!(step.reward, STEP_COST);
}

#[test]
fn guided_user_follows_to_next_and_target_clears_on_arrival() {
    let s = sim(certain());
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, L);
    s.step(&mut st, Action::Guidance(B));
    s.step(&mut st, Action::Goto(B));
    assert_eq!((st.robot_room(), st.user_room()), (K, K));
    assert_eq!(
        st.follow_target(),
        Some(B),
        "kept while together and not yet there"
    );
    s.step(&mut st, Action::Goto(B));
    assert_eq!((st.robot_room(), st.user_room()), (B, B));
    assert_eq!(st.follow_target(), None, "cleared when the user reaches r");
}

#[test]
fn guided_user_strays_with_p_user_follow_noise() {
    let s = sim(EnvConfig {
        p_user_follow_noise: 1.0,
        ..certain()
    });
    let e = entity_of(s.domain(), L);
    let mut seen = [false; 3];
    for seed in 0..200 {
        let mut st = s.new_state(seed);
        let h = path_house(s.domain());
        st.set_task(h, &[(e, 0)]);
        st.set_positions(L, L, Some(K));
        s.step(&mut st, Action::Goto(K));
        assert_ne!(st.user_room(), K, "a straying user never goes to next");
        seen[st.user_room().index()] = true;
        if st.user_room() != st.robot_room() {
            assert_eq!(st.follow_target(), None, "cleared once apart");
        }
    }
    assert_eq!(
        seen,
        [true, false, true],
        "any room but next, the user's own included"
    );
}

#[test]
fn unguided_user_follows_with_p_user_follow_unguided_and_target_clears() {
    let s = sim(EnvConfig {
        p_user_follow_unguided: 1.0,
        ..certain()
    });
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, L);
    s.step(&mut st, Action::Goto(K));
    assert_eq!((st.robot_room(), st.user_room()), (K, K));
    let s = sim(certain());
    let mut st = state(&s, e, true, L, L);
    // Asked to come to the bedroom, but the robot goes to the kitchen.
    st.set_positions(L, L, Some(B));
    s.step(&mut st, Action::Goto(K));
    assert_eq!(st.user_room(), L, "not asked to this room: stays (p = 0)");
    assert_eq!(st.follow_target(), None);
}

#[test]
fn user_moves_to_next_even_when_the_robot_fails() {
    let s = sim(EnvConfig {
        p_nav_success: 0.0,
        ..certain()
    });
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, L);
    st.set_positions(L, L, Some(K));
    s.step(&mut st, Action::Goto(K));
    assert_eq!((st.robot_room(), st.user_room()), (L, K));
    assert_eq!(st.follow_target(), None, "reached r (and apart)");
}

#[test]
fn wander_only_after_non_goto_steps_together() {
    let s = sim(EnvConfig {
        p_user_wander: 1.0,
        ..certain()
    });
    let e = entity_of(s.domain(), K);
    // Stay together in the kitchen of the path house: the user walks to L or B.
    let mut st = state(&s, e, true, K, K);
    st.set_positions(K, K, Some(B));
    s.step(&mut st, Action::Stay);
    assert!(matches!(st.user_room(), L | B));
    assert_eq!(
        st.follow_target(),
        None,
        "wandering clears the follow target"
    );
    // Apart: no wandering.
    let mut st = state(&s, e, true, K, B);
    s.step(&mut st, Action::Stay);
    assert_eq!(st.user_room(), B);
    // After a goto: no wandering.
    let mut st = state(&s, e, true, L, L);
    st.set_positions(L, L, Some(K));
    s.step(&mut st, Action::Goto(K));
    assert_eq!((st.robot_room(), st.user_room()), (K, K));
    // After a report: the episode is over, no wandering.
    let mut st = state(&s, e, true, K, K);
    s.step(&mut st, Action::Report);
    assert_eq!(st.user_room(), K);
}

#[test]
fn report_terminates_with_the_delivered_share() {
    let s = sim(certain());
    let d = s.domain();
    let h = path_house(d);
    let (e0, e1) = (entity_of(d, L), EntityId(entity_of(d, L).0 + 1));
    let mut st = s.new_state(3);
    st.set_task(h, &[(e0, 0), (e1, 0)]);
    st.set_positions(L, L, None);
    s.step(&mut st, Action::Inform(e0));
    let step = s.step(&mut st, Action::Report);
    assert!(step.terminated && !step.truncated);
    assert_eq!(step.reward, 0.5);
    assert!(!st.stats().success);

    let mut st = s.new_state(3);
    st.set_task(h, &[(e0, 0), (e1, 0)]);
    st.set_positions(L, L, None);
    s.step(&mut st, Action::Inform(e0));
    s.step(&mut st, Action::Inform(e1));
    let step = s.step(&mut st, Action::Report);
    assert_eq!(step.reward, 1.0);
    assert!(st.stats().success);
    assert_eq!(st.stats().length, 3);
}

#[test]
fn truncation_at_max_steps_and_a_report_on_the_last_step_terminates() {
    let s = sim(EnvConfig {
        max_steps: 3,
        ..certain()
    });
    let mut st = s.new_state(5);
    assert!(!s.step(&mut st, Action::Stay).done());
    assert!(!s.step(&mut st, Action::Stay).done());
    let last = s.step(&mut st, Action::Stay);
    assert!(last.truncated && !last.terminated);
    assert_eq!(last.reward, STEP_COST);
    assert!(!st.stats().success);
    assert_eq!(st.stats().length, 3);

    let mut st = s.new_state(5);
    s.step(&mut st, Action::Stay);
    s.step(&mut st, Action::Stay);
    let last = s.step(&mut st, Action::Report);
    assert!(last.terminated && !last.truncated);
}

#[test]
fn observation_and_proximity() {
    let s = sim(certain());
    let e = entity_of(s.domain(), L);
    let mut st = state(&s, e, true, L, K);
    let step = s.step(&mut st, Action::Stay);
    assert!(!step.observation.user_present);
    assert_eq!(step.observation.t, 1);
    let step = s.step(&mut st, Action::Goto(K));
    assert!(step.observation.user_present);
    assert_eq!(step.observation.robot_room, K);
    s.step(&mut st, Action::Report);
    // Together after steps 2 and 3 of 3.
    assert!((st.stats().proximity_rate - 2.0 / 3.0).abs() < 1e-12);
}

#[test]
#[should_panic(expected = "finished episode")]
fn stepping_a_finished_episode_panics() {
    let s = sim(certain());
    let mut st = s.new_state(0);
    s.step(&mut st, Action::Report);
    s.step(&mut st, Action::Stay);
}

#[test]
fn dpp_decision_runs_the_planner_then_informs() {
    use dialnav_common::env::batch::EnvBatch;
    use dialnav_common::env::input::InputKind;
    let d = Domain::paper();
    let star = d
        .houses
        .iter()
        .find(|h| h.adjacent[0] == vec![K, B])
        .unwrap()
        .name
        .clone();
    let config = EnvConfig {
        houses: vec![star],
        p_user_start_with_robot: 1.0,
        ..certain()
    };
    let s = Arc::new(Sim::new(Arc::new(d), config, "test").unwrap());
    let mut batch = EnvBatch::new(s.clone(), InputKind::DpP, 1, 3);
    let bedroom_entity = s.domain().room_entities[B.index()].start as u32;
    batch.step_dialog(&[bedroom_entity]).unwrap();
    // guidance bedroom, goto bedroom (one hop in the star house), inform.
    assert_eq!(batch.last_env_steps(), 3);
    assert!((batch.rewards()[0] - 3.0 * STEP_COST).abs() < 1e-6);
    assert_eq!(batch.state(0).robot_room(), B);
    assert_eq!(batch.state(0).user_room(), B, "guided, the user came along");
    // An inform about the robot's own room is one step; report ends the episode.
    batch.step_dialog(&[bedroom_entity + 1]).unwrap();
    assert_eq!(batch.last_env_steps(), 1);
    batch.step_dialog(&[12]).unwrap();
    assert_eq!(batch.last_env_steps(), 1);
    assert!(batch.terminated()[0]);
    assert_eq!(batch.finished().len(), 1);
    assert_eq!(batch.finished()[0].1.length, 5);
    assert!(batch.step_dialog(&[13]).is_err(), "E + 1 decisions only");
}
