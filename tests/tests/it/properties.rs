//! Invariants of the simulator, the tracker and the batch, over random seeds
//! and random action sequences (proptest).

use std::sync::Arc;

use dialnav_common::env::act::{Action, ActionSpace, Feedback};
use dialnav_common::env::batch::EnvBatch;
use dialnav_common::env::input::{InputKind, InputLayout};
use dialnav_common::env::seeds::train_episode_seed;
use dialnav_common::env::sim::{EnvState, STEP_COST, Sim, Step};
use dialnav_common::env::tracker::Tracker;
use proptest::prelude::*;

fn paper() -> &'static Sim {
    static SIM: std::sync::OnceLock<Sim> = std::sync::OnceLock::new();
    SIM.get_or_init(Sim::paper)
}

/// Plays `actions` (indices, wrapped modulo A) from the episode of `seed`
/// until the episode ends or the actions run out; returns the steps.
fn play(sim: &Sim, seed: u64, actions: &[usize]) -> (EnvState, Vec<(Action, Step)>) {
    let space = sim.actions();
    let mut st = sim.new_state(seed);
    let mut steps = Vec::new();
    for &a in actions {
        let action = space.decode(a % space.len()).unwrap();
        let step = sim.step(&mut st, action);
        steps.push((action, step));
        if step.done() {
            break;
        }
    }
    (st, steps)
}

fn actions() -> impl Strategy<Value = Vec<usize>> {
    prop::collection::vec(0usize..20, 1..80)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn same_seed_same_episode(seed in any::<u64>(), acts in actions()) {
        let sim = paper();
        let (a, sa) = play(sim, seed, &acts);
        let (b, sb) = play(sim, seed, &acts);
        prop_assert_eq!(a, b);
        prop_assert_eq!(sa, sb);
    }

    #[test]
    fn an_episode_ends_by_max_steps(seed in any::<u64>(), acts in prop::collection::vec(0usize..18, 60..61)) {
        // Actions below 18 never report: the episode must be truncated at 50.
        let (st, steps) = play(paper(), seed, &acts);
        prop_assert_eq!(steps.len(), 50);
        prop_assert!(steps.last().unwrap().1.truncated);
        prop_assert!(st.is_done());
        prop_assert_eq!(st.stats().length, 50);
    }

    #[test]
    fn moves_feedback_and_rewards_follow_the_rules(seed in any::<u64>(), acts in actions()) {
        let sim = paper();
        let space = sim.actions();
        let mut st = sim.new_state(seed);
        let house = sim.domain().house(st.house()).clone();
        for &a in &acts {
            let action = space.decode(a % space.len()).unwrap();
            let (robot, user) = (st.robot_room(), st.user_room());
            let co = robot == user;
            let delivered_before = st.delivered_count().0;
            let step = sim.step(&mut st, action);
            // The robot moves only by goto, one edge at a time.
            if st.robot_room() != robot {
                prop_assert!(matches!(action, Action::Goto(_)));
                prop_assert_eq!(house.distance(robot, st.robot_room()), 1);
            }
            // The user moves only when together at the start of the step:
            // following a goto, or wandering one edge after any other action.
            if st.user_room() != user {
                prop_assert!(co);
                if !matches!(action, Action::Goto(r) if r != robot) {
                    prop_assert_eq!(house.distance(user, st.user_room()), 1);
                }
            }
            // Feedback only when together and about an entity of Q.
            if step.observation.feedback != Feedback::None {
                let Action::Inform(e) = action else { panic!("feedback after {action:?}") };
                prop_assert!(co);
                prop_assert!(st.required_value(e).is_some());
                prop_assert!(st.is_delivered(e));
            }
            prop_assert!(st.delivered_count().0 >= delivered_before);
            // Rewards.
            if action == Action::Report {
                let (d, q) = st.delivered_count();
                prop_assert!(step.terminated);
                prop_assert_eq!(step.reward, d as f32 / q as f32);
                prop_assert_eq!(st.stats().success, d == q);
            } else {
                prop_assert_eq!(step.reward, STEP_COST);
                prop_assert!(!step.terminated);
            }
            prop_assert_eq!(step.observation.user_present, st.robot_room() == st.user_room());
            prop_assert_eq!(step.observation.robot_room, st.robot_room());
            if step.done() {
                break;
            }
        }
    }

    #[test]
    fn requirements_are_distinct_and_in_range(seed in any::<u64>()) {
        let sim = paper();
        let st = sim.new_state(seed);
        let q: Vec<_> = st.requirements().collect();
        prop_assert_eq!(q.len(), 3);
        for e in q {
            prop_assert!(e.index() < 12);
            prop_assert!(st.required_value(e).unwrap() < 3);
        }
        prop_assert_eq!(st.robot_room(), sim.domain().entrance);
    }

    #[test]
    fn batch_stepping_equals_one_by_one_stepping(
        run_seed in any::<u64>(),
        steps in prop::collection::vec(prop::collection::vec(0u32..20, 4), 1..120),
        joint in any::<bool>(),
    ) {
        let sim = Arc::new(paper().clone());
        let kind = if joint { InputKind::Joint } else { InputKind::DpP };
        let layout = InputLayout::new(kind, ActionSpace::of(sim.domain()), 50);
        let mut batch = EnvBatch::new(sim.clone(), kind, 4, run_seed);
        // The same four environments, stepped one at a time.
        let mut solo: Vec<(EnvState, Tracker, Option<Action>, u64)> = (0..4u64)
            .map(|i| (sim.new_state(train_episode_seed(run_seed, i, 0)), Tracker::new(12), None, 1))
            .collect();
        let mut buf = vec![0.0f32; layout.dim];
        for acts in &steps {
            batch.step(acts).unwrap();
            for (i, (st, tracker, prev, episodes)) in solo.iter_mut().enumerate() {
                let action = sim.actions().decode(acts[i] as usize).unwrap();
                let step = sim.step(st, action);
                tracker.update(action, step.observation.feedback);
                *prev = Some(action);
                prop_assert_eq!(batch.rewards()[i], step.reward);
                prop_assert_eq!(batch.terminated()[i], step.terminated);
                prop_assert_eq!(batch.truncated()[i], step.truncated);
                layout.encode(&step.observation, tracker, *prev, &mut buf);
                let row = i * layout.dim..(i + 1) * layout.dim;
                if step.done() {
                    prop_assert_eq!(&batch.final_obs()[row.clone()], &buf[..]);
                    let stats = st.stats();
                    prop_assert!(batch.finished().contains(&(i, stats)));
                    let first = sim.reset(st, train_episode_seed(run_seed, i as u64, *episodes));
                    *episodes += 1;
                    tracker.reset();
                    *prev = None;
                    layout.encode(&first, tracker, None, &mut buf);
                }
                prop_assert_eq!(&batch.obs()[row], &buf[..]);
                prop_assert_eq!(batch.state(i), &*st);
            }
        }
    }
}

#[test]
fn batch_refuses_bad_actions_and_changes_nothing() {
    let sim = Arc::new(paper().clone());
    let mut batch = EnvBatch::new(sim, InputKind::Joint, 2, 9);
    let before = batch.obs().to_vec();
    assert!(batch.step(&[0]).is_err());
    let err = batch.step(&[0, 20]).unwrap_err().to_string();
    assert!(err.contains("environment 1") && err.contains("20"), "{err}");
    assert_eq!(batch.obs(), &before[..]);
    assert_eq!(batch.state(0).t(), 0);
}
