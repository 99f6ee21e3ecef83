//! Env slots (sync mode): the learner splits `ppo.num_envs` into slots, one
//! environment each, and hands them to actors in groups — contiguous runs of
//! slots that one actor simulates as one chunk. For each policy version the
//! learner takes exactly one chunk per group and asks for nothing
//! speculative, so sync mode wastes no chunk.
//!
//! Slot `s` in its `g`-th assignment plays its own seed streams
//! (`env::seeds::slot_episode_seed`, `slot_sampling_seed`), so which actor
//! holds a slot does not change what it simulates: with a fixed set of
//! actors that never fail, every run with the same seed sees the same
//! episodes. A slot's generation `g` rises each time it changes hands (its
//! episode in progress is abandoned there).
//!
//! The rules, as pure bookkeeping that unit tests drive without gRPC:
//! - a join gets one group of up to its `capacity` free slots (the lowest
//!   free run), or none: it waits idle;
//! - a leaving actor's slots go back to the pool and at once to idle actors;
//!   an actor that joined but never opened its weights stream within a
//!   grace leaves ([`SlotTable::expire_silent`]);
//! - slots still free when [`SlotTable::assign_orphans`] is called (the
//!   transport calls it after a bounded wait) go to idle actors, then to the
//!   actor holding the fewest slots, as an extra group: a lone actor with
//!   fewer environments than the batch collects several groups;
//! - at each version boundary ([`SlotTable::start_version`]) an actor with
//!   two or more groups gives one to an idle actor;
//! - a version's batch is complete when every slot has delivered once;
//!   slots a leaver already delivered for the current version start with
//!   the next one for their new holder (`HeldGroup::from`), so nobody
//!   collects a chunk that would be dropped.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use dialnav_common::agent::rollout::{HeldGroup, PolicyVersion};
use dialnav_common::env::seeds::SlotGroup;

/// What the table does with a chunk for a group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Counted into the version's batch; `complete`: every slot has now
    /// delivered.
    Accept {
        /// The batch is complete.
        complete: bool,
    },
    /// This group already delivered for this version, or the chunk is of
    /// another version: dropped.
    Stale,
    /// The actor does not hold that group (it was reassigned): refused.
    NotHeld,
}

#[derive(Debug, Clone)]
struct Actor {
    capacity: usize,
    held: Vec<HeldGroup>,
    joined: Instant,
    streaming: bool,
}

/// Which actor holds which slots, and which slots have delivered for the
/// current version.
#[derive(Debug, Clone)]
pub struct SlotTable {
    /// The holder (run id) of each slot.
    holder: Vec<Option<u64>>,
    /// How often each slot has been assigned (its next generation).
    assigned: Vec<u64>,
    /// The slot delivered its chunk for the current version.
    covered: Vec<bool>,
    actors: BTreeMap<u64, Actor>,
    version: PolicyVersion,
    reassignments: u64,
}

impl SlotTable {
    /// `num_slots` free slots, at version 0.
    pub fn new(num_slots: usize) -> SlotTable {
        SlotTable {
            holder: vec![None; num_slots],
            assigned: vec![0; num_slots],
            covered: vec![false; num_slots],
            actors: BTreeMap::new(),
            version: PolicyVersion(0),
            reassignments: 0,
        }
    }

    /// Slots in all.
    pub fn num_slots(&self) -> usize {
        self.holder.len()
    }

    /// Slots held by some actor.
    pub fn assigned_slots(&self) -> usize {
        self.holder.iter().filter(|h| h.is_some()).count()
    }

    /// Slots no actor holds.
    pub fn free_slots(&self) -> usize {
        self.num_slots() - self.assigned_slots()
    }

    /// Actors holding no slot.
    pub fn idle_actors(&self) -> usize {
        self.actors.values().filter(|a| a.held.is_empty()).count()
    }

    /// Groups that changed hands after their first assignment.
    pub fn reassignments(&self) -> u64 {
        self.reassignments
    }

    /// The version being collected for.
    pub fn version(&self) -> PolicyVersion {
        self.version
    }

    /// The groups `run_id` holds, in slot order (empty: idle or unknown).
    pub fn held(&self, run_id: u64) -> Vec<HeldGroup> {
        let mut held = self
            .actors
            .get(&run_id)
            .map(|a| a.held.clone())
            .unwrap_or_default();
        held.sort();
        held
    }

    /// Every held group with its holder, in slot order.
    pub fn assignment(&self) -> Vec<(HeldGroup, u64)> {
        let mut all: Vec<(HeldGroup, u64)> = self
            .actors
            .iter()
            .flat_map(|(&id, a)| a.held.iter().map(move |&g| (g, id)))
            .collect();
        all.sort();
        all
    }

    /// The lowest run of free slots of one coverage (delivered for this
    /// version or not), at most `capacity` long.
    fn free_run(&self, capacity: usize) -> Option<(usize, usize)> {
        let first = self.holder.iter().position(Option::is_none)?;
        let covered = self.covered[first];
        let count = (first..self.num_slots())
            .take(capacity)
            .take_while(|&s| self.holder[s].is_none() && self.covered[s] == covered)
            .count();
        Some((first, count))
    }

    /// Gives `run_id` the lowest free run of at most its capacity.
    fn give_free_run(&mut self, run_id: u64) -> Option<HeldGroup> {
        let capacity = self.actors.get(&run_id)?.capacity;
        let (first, count) = self.free_run(capacity)?;
        let slots = first..first + count;
        let generation = self.assigned[slots.clone()]
            .iter()
            .copied()
            .max()
            .unwrap_or(0);
        if generation > 0 {
            self.reassignments += 1;
        }
        for s in slots {
            self.holder[s] = Some(run_id);
            self.assigned[s] = generation + 1;
        }
        let held = HeldGroup {
            group: SlotGroup {
                first,
                count,
                generation,
            },
            from: if self.covered[first] {
                self.version.next()
            } else {
                self.version
            },
        };
        self.actors
            .get_mut(&run_id)
            .expect("checked above")
            .held
            .push(held);
        Some(held)
    }

    /// Free slots to idle actors, lowest run first, in run-id order.
    fn fill_idle(&mut self) {
        let idle: Vec<u64> = self
            .actors
            .iter()
            .filter(|(_, a)| a.held.is_empty())
            .map(|(&id, _)| id)
            .collect();
        for id in idle {
            if self.give_free_run(id).is_none() {
                break;
            }
        }
    }

    /// An actor joins at `now` with room for `capacity` environments per
    /// group; it gets one group of free slots, or none (it waits idle).
    /// Joining again with a known run id changes nothing.
    pub fn join(&mut self, run_id: u64, capacity: usize, now: Instant) -> Vec<HeldGroup> {
        if let std::collections::btree_map::Entry::Vacant(e) = self.actors.entry(run_id) {
            e.insert(Actor {
                capacity: capacity.max(1),
                held: Vec::new(),
                joined: now,
                streaming: false,
            });
            self.give_free_run(run_id);
        }
        self.held(run_id)
    }

    /// The actor opened its weights stream (it is not silent); false for a
    /// run id the table does not know.
    pub fn stream_opened(&mut self, run_id: u64) -> bool {
        self.actors
            .get_mut(&run_id)
            .map(|a| a.streaming = true)
            .is_some()
    }

    /// Actors that joined more than `grace` before `now` and never opened
    /// their weights stream leave; returns their run ids.
    pub fn expire_silent(&mut self, now: Instant, grace: Duration) -> Vec<u64> {
        let silent: Vec<u64> = self
            .actors
            .iter()
            .filter(|(_, a)| !a.streaming && now.saturating_duration_since(a.joined) > grace)
            .map(|(&id, _)| id)
            .collect();
        for &id in &silent {
            self.leave(id);
        }
        silent
    }

    /// An actor left: its slots go back to the pool, and at once to idle
    /// actors. Returns the groups it held.
    pub fn leave(&mut self, run_id: u64) -> Vec<HeldGroup> {
        let Some(actor) = self.actors.remove(&run_id) else {
            return Vec::new();
        };
        for h in &mut self.holder {
            if *h == Some(run_id) {
                *h = None;
            }
        }
        self.fill_idle();
        let mut held = actor.held;
        held.sort();
        held
    }

    /// Free slots, after the bounded wait for a joining or idle actor: idle
    /// actors first, then the actor holding the fewest slots (ties: the
    /// lowest run id) takes them as extra groups. Returns whether anything
    /// was assigned.
    pub fn assign_orphans(&mut self) -> bool {
        let before = self.assigned_slots();
        self.fill_idle();
        while self.free_run(usize::MAX).is_some() {
            let Some(id) = self
                .actors
                .iter()
                .min_by_key(|&(&id, a)| (a.held.iter().map(|h| h.group.count).sum::<usize>(), id))
                .map(|(&id, _)| id)
            else {
                break;
            };
            if self.give_free_run(id).is_none() {
                break;
            }
        }
        self.assigned_slots() > before
    }

    /// A new version's batch begins: nothing delivered yet; an actor with
    /// two or more groups hands one (its highest) to each idle actor.
    pub fn start_version(&mut self, version: PolicyVersion) {
        self.version = version;
        self.covered.fill(false);
        loop {
            let idle = self
                .actors
                .iter()
                .find(|(_, a)| a.held.is_empty())
                .map(|(&id, _)| id);
            let donor = self
                .actors
                .iter()
                .filter(|(_, a)| a.held.len() >= 2)
                .max_by_key(|&(&id, a)| (a.held.len(), std::cmp::Reverse(id)))
                .map(|(&id, _)| id);
            let (Some(idle), Some(donor)) = (idle, donor) else {
                break;
            };
            let held = &mut self.actors.get_mut(&donor).expect("found above").held;
            held.sort();
            let moved = held.pop().expect("two or more");
            for s in moved.group.slots() {
                self.holder[s] = None;
            }
            self.give_free_run(idle);
        }
    }

    /// A chunk of `version` for `group` from `run_id`.
    pub fn deliver(&mut self, run_id: u64, group: SlotGroup, version: PolicyVersion) -> Delivery {
        let held = self
            .actors
            .get(&run_id)
            .is_some_and(|a| a.held.iter().any(|h| h.group == group));
        if !held {
            return Delivery::NotHeld;
        }
        if version != self.version || group.slots().any(|s| self.covered[s]) {
            return Delivery::Stale;
        }
        for s in group.slots() {
            self.covered[s] = true;
        }
        Delivery::Accept {
            complete: self.complete(),
        }
    }

    /// Every slot has delivered for the current version.
    pub fn complete(&self) -> bool {
        self.covered.iter().all(|c| *c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const V0: PolicyVersion = PolicyVersion(0);
    const V1: PolicyVersion = PolicyVersion(1);

    fn g(first: usize, count: usize, generation: u64) -> SlotGroup {
        SlotGroup {
            first,
            count,
            generation,
        }
    }

    fn h(first: usize, count: usize, generation: u64, from: u64) -> HeldGroup {
        HeldGroup {
            group: g(first, count, generation),
            from: PolicyVersion(from),
        }
    }

    fn now() -> Instant {
        Instant::now()
    }

    #[test]
    fn two_actors_split_the_slots_and_each_delivers_once_per_version() {
        let mut t = SlotTable::new(32);
        assert_eq!(t.join(1, 16, now()), vec![h(0, 16, 0, 0)]);
        assert_eq!(t.join(2, 16, now()), vec![h(16, 16, 0, 0)]);
        assert_eq!((t.assigned_slots(), t.idle_actors()), (32, 0));
        assert_eq!(
            t.deliver(1, g(0, 16, 0), V0),
            Delivery::Accept { complete: false }
        );
        assert_eq!(
            t.deliver(1, g(0, 16, 0), V0),
            Delivery::Stale,
            "no second chunk"
        );
        assert_eq!(
            t.deliver(2, g(16, 16, 0), V0),
            Delivery::Accept { complete: true }
        );
        t.start_version(V1);
        assert!(!t.complete());
        assert_eq!(
            t.deliver(2, g(16, 16, 0), V0),
            Delivery::Stale,
            "an old version"
        );
        assert_eq!(t.deliver(1, g(16, 16, 0), V1), Delivery::NotHeld);
        assert_eq!(t.reassignments(), 0);
    }

    #[test]
    fn more_actors_than_slots_wait_idle_and_take_over_when_one_leaves() {
        let mut t = SlotTable::new(32);
        t.join(1, 16, now());
        t.join(2, 16, now());
        assert!(t.join(3, 16, now()).is_empty(), "no free slot: idle");
        assert_eq!(t.idle_actors(), 1);
        // Actor 1 leaves mid-version, before delivering: its group goes to
        // the idle actor at once, one generation on, for this version.
        assert_eq!(
            t.deliver(2, g(16, 16, 0), V0),
            Delivery::Accept { complete: false }
        );
        assert_eq!(t.leave(1), vec![h(0, 16, 0, 0)]);
        assert_eq!(t.held(3), vec![h(0, 16, 1, 0)]);
        assert_eq!((t.idle_actors(), t.reassignments()), (0, 1));
        assert_eq!(
            t.deliver(3, g(0, 16, 1), V0),
            Delivery::Accept { complete: true }
        );
    }

    #[test]
    fn a_leaver_that_delivered_hands_its_slots_over_from_the_next_version() {
        let mut t = SlotTable::new(32);
        t.join(1, 16, now());
        t.join(2, 16, now());
        t.join(3, 16, now());
        assert_eq!(
            t.deliver(1, g(0, 16, 0), V0),
            Delivery::Accept { complete: false }
        );
        t.leave(1);
        // Slots 0..16 delivered version 0 already: the new holder starts
        // with version 1, and the batch needs only actor 2's chunk.
        assert_eq!(t.held(3), vec![h(0, 16, 1, 1)]);
        assert_eq!(
            t.deliver(3, g(0, 16, 1), V0),
            Delivery::Stale,
            "covered by the leaver's chunk"
        );
        assert_eq!(
            t.deliver(2, g(16, 16, 0), V0),
            Delivery::Accept { complete: true }
        );
        t.start_version(V1);
        assert_eq!(
            t.deliver(3, g(0, 16, 1), V1),
            Delivery::Accept { complete: false }
        );
    }

    #[test]
    fn a_lone_small_actor_takes_the_orphans_and_gives_them_back_to_a_late_joiner() {
        let mut t = SlotTable::new(32);
        assert_eq!(t.join(1, 8, now()), vec![h(0, 8, 0, 0)]);
        assert_eq!((t.assigned_slots(), t.free_slots()), (8, 24));
        assert!(t.assign_orphans());
        assert_eq!(
            t.held(1),
            vec![h(0, 8, 0, 0), h(8, 8, 0, 0), h(16, 8, 0, 0), h(24, 8, 0, 0)]
        );
        for first in [0, 8, 16] {
            assert_eq!(
                t.deliver(1, g(first, 8, 0), V0),
                Delivery::Accept { complete: false }
            );
        }
        assert_eq!(
            t.deliver(1, g(24, 8, 0), V0),
            Delivery::Accept { complete: true }
        );
        // A second actor joins late: idle until the version boundary, then
        // it gets one of the lone actor's groups.
        assert!(t.join(2, 8, now()).is_empty());
        t.start_version(V1);
        assert_eq!(
            t.held(1),
            vec![h(0, 8, 0, 0), h(8, 8, 0, 0), h(16, 8, 0, 0)]
        );
        assert_eq!(t.held(2), vec![h(24, 8, 1, 1)]);
        assert_eq!(t.reassignments(), 1);
        assert!(!t.assign_orphans(), "nothing is free");
    }

    #[test]
    fn an_actor_that_never_streams_leaves_after_the_grace() {
        let mut t = SlotTable::new(32);
        let start = now();
        t.join(1, 16, start);
        t.join(2, 16, start);
        assert!(t.stream_opened(2));
        assert!(!t.stream_opened(9), "unknown run");
        let grace = Duration::from_secs(10);
        assert_eq!(
            t.expire_silent(start + Duration::from_secs(5), grace),
            Vec::<u64>::new()
        );
        assert_eq!(
            t.expire_silent(start + Duration::from_secs(11), grace),
            vec![1]
        );
        assert_eq!(t.free_slots(), 16);
        assert_eq!(t.held(2), vec![h(16, 16, 0, 0)]);
    }

    #[test]
    fn an_unfilled_table_is_never_complete() {
        let mut t = SlotTable::new(32);
        t.join(1, 16, now());
        assert_eq!(
            t.deliver(1, g(0, 16, 0), V0),
            Delivery::Accept { complete: false }
        );
        assert!(!t.complete(), "half the slots have no actor");
        assert_eq!(t.leave(7), Vec::<HeldGroup>::new(), "an unknown actor");
        assert_eq!(
            t.join(1, 16, now()),
            vec![h(0, 16, 0, 0)],
            "joining twice changes nothing"
        );
    }
}
