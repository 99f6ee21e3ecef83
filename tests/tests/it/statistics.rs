//! With fixed seeds, the random draws of ENV_SPEC §2 and §4 come out at the
//! configured probabilities: each frequency is within 4.5 binomial standard
//! errors of its probability.

use std::sync::Arc;

use dialnav_common::env::act::{Action, Feedback};
use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::domain::Domain;
use dialnav_common::env::ids::{EntityId, HouseId, RoomId};
use dialnav_common::env::sim::{EnvState, Sim};

const N: u64 = 40_000;
const L: RoomId = RoomId(0);
const K: RoomId = RoomId(1);
const B: RoomId = RoomId(2);

/// Asserts that `hits` out of `n` is a plausible draw of probability `p`.
#[track_caller]
fn assert_rate(what: &str, hits: u64, n: u64, p: f64) {
    let rate = hits as f64 / n as f64;
    let se = (p * (1.0 - p) / n as f64).sqrt().max(1e-9);
    assert!(
        (rate - p).abs() <= 4.5 * se,
        "{what}: {hits}/{n} = {rate:.4}, expected {p} ± {:.4}",
        4.5 * se
    );
}

/// Distinct, unusual probabilities so a swapped parameter shows.
fn config() -> EnvConfig {
    EnvConfig {
        p_user_start_with_robot: 0.37,
        p_hear_same_room: 0.83,
        p_hear_other_room: 0.27,
        p_feedback_flip: 0.13,
        p_nav_success: 0.71,
        p_user_follow_noise: 0.19,
        p_user_follow_unguided: 0.43,
        p_user_wander: 0.11,
        ..EnvConfig::default()
    }
}

fn sim() -> Sim {
    Sim::new(Arc::new(Domain::paper()), config(), "test").unwrap()
}

/// A fresh state for trial `i`, in the star house (livingroom in the
/// middle), with the first livingroom entity required and met by the house.
fn trial(
    s: &Sim,
    i: u64,
    robot: RoomId,
    user: RoomId,
    follow: Option<RoomId>,
) -> (EnvState, EntityId) {
    let d = s.domain();
    let h = HouseId::from_index(
        d.houses
            .iter()
            .position(|h| h.adjacent[0] == vec![K, B])
            .expect("a star house"),
    );
    let mut st = s.new_state(0x5eed_0000 + i);
    let e = EntityId::from_index(d.room_entities[0].start);
    st.set_task(h, &[(e, d.house(h).values[e.index()])]);
    st.set_positions(robot, user, follow);
    (st, e)
}

#[test]
fn hearing_and_feedback_flips() {
    let s = sim();
    let (mut heard, mut positive) = (0, 0);
    for i in 0..N {
        let (mut st, e) = trial(&s, i, L, L, None);
        match s.step(&mut st, Action::Inform(e)).observation.feedback {
            Feedback::None => {}
            Feedback::Positive => (heard, positive) = (heard + 1, positive + 1),
            Feedback::Negative => heard += 1,
        }
    }
    assert_rate("heard, same room", heard, N, 0.83);
    assert_rate("truthful feedback", positive, heard, 1.0 - 0.13);

    let mut heard = 0;
    for i in 0..N {
        // The robot and user in the kitchen, the inform about the livingroom.
        let (mut st, e) = trial(&s, i, K, K, None);
        heard +=
            u64::from(s.step(&mut st, Action::Inform(e)).observation.feedback != Feedback::None);
    }
    assert_rate("heard, other room", heard, N, 0.27);
}

#[test]
fn navigation_and_following() {
    let s = sim();
    // Robot alone: moves with p_nav_success.
    let mut moved = 0;
    for i in 0..N {
        let (mut st, _) = trial(&s, i, L, B, None);
        s.step(&mut st, Action::Goto(K));
        moved += u64::from(st.robot_room() == K);
    }
    assert_rate("robot moves", moved, N, 0.71);

    // Guided user: to next with 1 - p_user_follow_noise, else uniformly one
    // of the other two rooms.
    let (mut to_next, mut to_l, mut to_b) = (0, 0, 0);
    for i in 0..N {
        let (mut st, _) = trial(&s, i, L, L, Some(K));
        s.step(&mut st, Action::Goto(K));
        match st.user_room() {
            K => to_next += 1,
            L => to_l += 1,
            _ => to_b += 1,
        }
    }
    assert_rate("guided user follows", to_next, N, 1.0 - 0.19);
    assert_rate("straying user stays in its room", to_l, to_l + to_b, 0.5);

    // Unguided user: to next with p_user_follow_unguided, else stays.
    let (mut followed, mut stayed) = (0, 0);
    for i in 0..N {
        let (mut st, _) = trial(&s, i, L, L, None);
        s.step(&mut st, Action::Goto(B));
        followed += u64::from(st.user_room() == B);
        stayed += u64::from(st.user_room() == L);
    }
    assert_rate("unguided user follows", followed, N, 0.43);
    assert_eq!(followed + stayed, N);
}

#[test]
fn wandering() {
    let s = sim();
    let (mut wandered, mut to_k) = (0, 0);
    for i in 0..N {
        let (mut st, _) = trial(&s, i, L, L, None);
        s.step(&mut st, Action::Stay);
        if st.user_room() != L {
            wandered += 1;
            to_k += u64::from(st.user_room() == K);
        }
    }
    assert_rate("user wanders", wandered, N, 0.11);
    assert_rate("wanders to each neighbour alike", to_k, wandered, 0.5);
}

#[test]
fn episode_start_draws() {
    let s = sim();
    let d = s.domain();
    let (mut with_robot, mut in_kitchen) = (0, 0);
    let mut houses = [0u64; 10];
    let mut entities = [0u64; 12];
    let mut value0 = 0;
    for seed in 0..N {
        let st = s.new_state(seed);
        assert_eq!(st.robot_room(), d.entrance);
        if st.user_room() == d.entrance {
            with_robot += 1;
        } else {
            in_kitchen += u64::from(st.user_room() == K);
        }
        houses[st.house().index()] += 1;
        for e in st.requirements() {
            entities[e.index()] += 1;
            value0 += u64::from(st.required_value(e) == Some(0));
        }
    }
    assert_rate("user starts with the robot", with_robot, N, 0.37);
    assert_rate("apart user in the kitchen", in_kitchen, N - with_robot, 0.5);
    for (h, &c) in houses.iter().enumerate() {
        assert_rate(&format!("house {h}"), c, N, 0.1);
    }
    for (e, &c) in entities.iter().enumerate() {
        assert_rate(&format!("entity {e} required"), c, N, 3.0 / 12.0);
    }
    assert_rate("required value is the first", value0, 3 * N, 1.0 / 3.0);
}

#[test]
fn house_split_restricts_the_draw() {
    let d = Arc::new(Domain::paper());
    let names = vec![d.houses[2].name.clone(), d.houses[7].name.clone()];
    let s = Sim::new(
        d,
        EnvConfig {
            houses: names,
            ..config()
        },
        "test",
    )
    .unwrap();
    let mut third = 0;
    for seed in 0..N {
        let h = s.new_state(seed).house().index();
        assert!(h == 2 || h == 7);
        third += u64::from(h == 2);
    }
    assert_rate("split house 2", third, N, 0.5);
}
