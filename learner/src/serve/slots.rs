//! Env slots (sync mode): the learner splits `ppo.num_envs` into slots, one
//! environment each, and hands them to actors in groups — contiguous runs of
//! slots that one actor simulates as one chunk. For each policy version the
//! learner takes exactly one chunk per assigned group and asks for nothing
//! speculative, so sync mode wastes no chunk.
//!
//! Slot `s` in its `g`-th assignment plays its own seed stream (episode seeds
//! and action sampling derived from the run seed, `s` and `g`), so which
//! actor holds a slot does not change what it simulates: with a fixed set of
//! actors that never fail, every run with the same seed sees the same
//! episodes. A slot's generation `g` rises each time it changes hands (its
//! episode in progress is abandoned there).
//!
//! The rules, as pure bookkeeping that unit tests drive without gRPC:
//! - a join gets one group of up to its `capacity` free slots (the lowest
//!   free run), or none: it waits idle;
//! - a leaving actor's slots go back to the pool and at once to idle actors;
//! - slots still free when [`SlotTable::assign_orphans`] is called (the
//!   service calls it after a bounded wait) go to the actor holding the
//!   fewest slots, as an extra group: a lone actor with fewer environments
//!   than the batch collects several groups;
//! - at each version boundary ([`SlotTable::start_version`]) an actor with
//!   two or more groups gives one to an idle actor.

use std::collections::{BTreeMap, BTreeSet};

use dialnav_common::agent::rollout::PolicyVersion;

/// A run of slots one actor simulates as one chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SlotGroup {
    /// The first slot.
    pub first: usize,
    /// How many slots (the chunk's `num_envs`).
    pub count: usize,
    /// The assignment's generation (the slots' seed streams depend on it).
    pub generation: u64,
}

/// What the table does with a chunk for a group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Counted into the version's batch; `complete`: every assigned group
    /// has now delivered.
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
    groups: Vec<SlotGroup>,
}

/// Which actor holds which slots, and what has been delivered this version.
#[derive(Debug, Clone)]
pub struct SlotTable {
    /// The holder (run id) of each slot.
    holder: Vec<Option<u64>>,
    /// Each slot's generation: how often it has been assigned before.
    generation: Vec<u64>,
    /// How often each slot has been assigned (the next generation).
    assigned: Vec<u64>,
    actors: BTreeMap<u64, Actor>,
    version: PolicyVersion,
    delivered: BTreeSet<SlotGroup>,
    reassignments: u64,
}

impl SlotTable {
    /// `num_slots` free slots, at version 0.
    pub fn new(num_slots: usize) -> SlotTable {
        SlotTable {
            holder: vec![None; num_slots],
            generation: vec![0; num_slots],
            assigned: vec![0; num_slots],
            actors: BTreeMap::new(),
            version: PolicyVersion(0),
            delivered: BTreeSet::new(),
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

    /// Actors holding no slot.
    pub fn idle_actors(&self) -> usize {
        self.actors.values().filter(|a| a.groups.is_empty()).count()
    }

    /// Groups that changed hands after their first assignment.
    pub fn reassignments(&self) -> u64 {
        self.reassignments
    }

    /// The groups `run_id` holds, in slot order (empty: idle or unknown).
    pub fn groups(&self, run_id: u64) -> Vec<SlotGroup> {
        let mut g = self
            .actors
            .get(&run_id)
            .map(|a| a.groups.clone())
            .unwrap_or_default();
        g.sort();
        g
    }

    /// Every assigned group with its holder, in slot order.
    pub fn assignment(&self) -> Vec<(SlotGroup, u64)> {
        let mut all: Vec<(SlotGroup, u64)> = self
            .actors
            .iter()
            .flat_map(|(&id, a)| a.groups.iter().map(move |&g| (g, id)))
            .collect();
        all.sort();
        all
    }

    /// The lowest run of free slots, at most `capacity` long.
    fn free_run(&self, capacity: usize) -> Option<(usize, usize)> {
        let first = self.holder.iter().position(Option::is_none)?;
        let count = self.holder[first..]
            .iter()
            .take(capacity)
            .take_while(|h| h.is_none())
            .count();
        Some((first, count))
    }

    /// Gives `run_id` the lowest free run of at most its capacity.
    fn give_free_run(&mut self, run_id: u64) -> Option<SlotGroup> {
        let capacity = self.actors.get(&run_id)?.capacity;
        let (first, count) = self.free_run(capacity)?;
        let generation = self.assigned[first..first + count]
            .iter()
            .copied()
            .max()
            .unwrap_or(0);
        if generation > 0 {
            self.reassignments += 1;
        }
        for s in first..first + count {
            self.holder[s] = Some(run_id);
            self.generation[s] = generation;
            self.assigned[s] = generation + 1;
        }
        let group = SlotGroup {
            first,
            count,
            generation,
        };
        self.actors
            .get_mut(&run_id)
            .expect("checked above")
            .groups
            .push(group);
        Some(group)
    }

    /// Free slots to idle actors, lowest run first, in join order.
    fn fill_idle(&mut self) {
        let idle: Vec<u64> = self
            .actors
            .iter()
            .filter(|(_, a)| a.groups.is_empty())
            .map(|(&id, _)| id)
            .collect();
        for id in idle {
            if self.give_free_run(id).is_none() {
                break;
            }
        }
    }

    /// An actor joins with room for `capacity` environments; it gets one
    /// group of free slots, or none (it waits idle). Joining again with a
    /// known run id changes nothing.
    pub fn join(&mut self, run_id: u64, capacity: usize) -> Option<SlotGroup> {
        if self.actors.contains_key(&run_id) {
            return self.groups(run_id).first().copied();
        }
        self.actors.insert(
            run_id,
            Actor {
                capacity: capacity.max(1),
                groups: Vec::new(),
            },
        );
        self.give_free_run(run_id)
    }

    /// An actor left: its slots go back to the pool, and at once to idle
    /// actors. Returns the groups it held.
    pub fn leave(&mut self, run_id: u64) -> Vec<SlotGroup> {
        let Some(actor) = self.actors.remove(&run_id) else {
            return Vec::new();
        };
        for h in &mut self.holder {
            if *h == Some(run_id) {
                *h = None;
            }
        }
        self.fill_idle();
        actor.groups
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
                .min_by_key(|&(&id, a)| (a.groups.iter().map(|g| g.count).sum::<usize>(), id))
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
        self.delivered.clear();
        loop {
            let idle = self
                .actors
                .iter()
                .find(|(_, a)| a.groups.is_empty())
                .map(|(&id, _)| id);
            let donor = self
                .actors
                .iter()
                .filter(|(_, a)| a.groups.len() >= 2)
                .max_by_key(|&(&id, a)| (a.groups.len(), std::cmp::Reverse(id)))
                .map(|(&id, _)| id);
            let (Some(idle), Some(donor)) = (idle, donor) else {
                break;
            };
            let groups = &mut self.actors.get_mut(&donor).expect("found above").groups;
            groups.sort();
            let moved = groups.pop().expect("two or more");
            for s in moved.first..moved.first + moved.count {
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
            .is_some_and(|a| a.groups.contains(&group));
        if !held {
            return Delivery::NotHeld;
        }
        if version != self.version || !self.delivered.insert(group) {
            return Delivery::Stale;
        }
        Delivery::Accept {
            complete: self.complete(),
        }
    }

    /// Every slot is assigned and every assigned group has delivered for
    /// the current version.
    pub fn complete(&self) -> bool {
        self.assigned_slots() == self.num_slots()
            && self
                .actors
                .values()
                .flat_map(|a| a.groups.iter())
                .all(|g| self.delivered.contains(g))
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

    #[test]
    fn two_actors_split_the_slots_and_each_delivers_once_per_version() {
        let mut t = SlotTable::new(32);
        assert_eq!(t.join(1, 16), Some(g(0, 16, 0)));
        assert_eq!(t.join(2, 16), Some(g(16, 16, 0)));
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
        t.join(1, 16);
        t.join(2, 16);
        assert_eq!(t.join(3, 16), None, "no free slot: idle");
        assert_eq!(t.idle_actors(), 1);
        // Actor 1 leaves mid-version, before delivering: its group goes to
        // the idle actor at once, one generation on.
        assert_eq!(
            t.deliver(2, g(16, 16, 0), V0),
            Delivery::Accept { complete: false }
        );
        assert_eq!(t.leave(1), vec![g(0, 16, 0)]);
        assert_eq!(t.groups(3), vec![g(0, 16, 1)]);
        assert_eq!((t.idle_actors(), t.reassignments()), (0, 1));
        assert_eq!(
            t.deliver(3, g(0, 16, 1), V0),
            Delivery::Accept { complete: true }
        );
    }

    #[test]
    fn a_lone_small_actor_takes_the_orphans_and_gives_them_back_to_a_late_joiner() {
        let mut t = SlotTable::new(32);
        assert_eq!(t.join(1, 8), Some(g(0, 8, 0)));
        assert_eq!(t.assigned_slots(), 8);
        assert!(t.assign_orphans());
        assert_eq!(
            t.groups(1),
            vec![g(0, 8, 0), g(8, 8, 0), g(16, 8, 0), g(24, 8, 0)]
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
        assert_eq!(t.join(2, 8), None);
        t.start_version(V1);
        assert_eq!(t.groups(1), vec![g(0, 8, 0), g(8, 8, 0), g(16, 8, 0)]);
        assert_eq!(t.groups(2), vec![g(24, 8, 1)]);
        assert_eq!(t.reassignments(), 1);
        assert!(!t.assign_orphans(), "nothing is free");
    }

    #[test]
    fn an_unfilled_table_is_never_complete() {
        let mut t = SlotTable::new(32);
        t.join(1, 16);
        assert_eq!(
            t.deliver(1, g(0, 16, 0), V0),
            Delivery::Accept { complete: false }
        );
        assert!(!t.complete(), "half the slots have no actor");
        assert_eq!(t.leave(7), vec![], "an unknown actor");
        assert_eq!(
            t.join(1, 16),
            Some(g(0, 16, 0)),
            "joining twice changes nothing"
        );
    }
}
