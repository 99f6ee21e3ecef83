//! The intake: what the service does with a chunk that passed the wire
//! checks — accept it into the current batch, drop it as stale, or refuse a
//! version the learner never published or a slot group the actor does not
//! hold — and the run ids joins gave out. In sync mode it owns the
//! [`SlotTable`].
//!
//! [`Intake::decide`] is pure bookkeeping (no gRPC, no queue), so the rules
//! of sync and async mode are unit-tested here.

use std::collections::{HashSet, VecDeque};

use dialnav_common::agent::rollout::{PolicyVersion, StalenessPolicy};
use dialnav_common::env::seeds::SlotGroup;

use crate::serve::slots::{Delivery, SlotTable};

/// Run ids the learner remembers (the most recent joins).
pub const KNOWN_RUNS: usize = 4096;

/// What the intake does with a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Counted into the current batch (the caller queues it); `want_more`:
    /// the actor may send another chunk of this version (async mode; in
    /// sync mode each group delivers once per version).
    Accept {
        /// Whether the actor should send another chunk of this version.
        want_more: bool,
    },
    /// Too old a version, or (sync mode) the group already delivered.
    Stale,
    /// A version newer than the learner's current one.
    Future(PolicyVersion),
    /// Sync mode: a chunk of no slot group, or of one the actor does not
    /// hold (it was reassigned).
    NotHeld(Option<SlotGroup>),
}

/// The current version, how much of its batch has arrived, and the run ids
/// joins gave out.
#[derive(Debug)]
pub struct Intake {
    staleness: StalenessPolicy,
    current: PolicyVersion,
    /// Sync mode's env slots (`None` in async mode).
    slots: Option<SlotTable>,
    runs: HashSet<u64>,
    order: VecDeque<u64>,
    joins: u64,
}

impl Intake {
    /// An intake for batches of `batch_target` environments (`ppo.num_envs`,
    /// as many env slots in sync mode) under `staleness`, at version 0.
    pub fn new(staleness: StalenessPolicy, batch_target: usize) -> Intake {
        Intake {
            staleness,
            current: PolicyVersion(0),
            slots: (staleness == StalenessPolicy::Sync).then(|| SlotTable::new(batch_target)),
            runs: HashSet::new(),
            order: VecDeque::new(),
            joins: 0,
        }
    }

    /// The version being collected for.
    pub fn current(&self) -> PolicyVersion {
        self.current
    }

    /// Sync mode's env slots (`None` in async mode).
    pub fn slots(&self) -> Option<&SlotTable> {
        self.slots.as_ref()
    }

    /// Sync mode's env slots, to change (`None` in async mode).
    pub fn slots_mut(&mut self) -> Option<&mut SlotTable> {
        self.slots.as_mut()
    }

    /// A new batch begins for `version` (a publish, or the ingest
    /// benchmark's next batch).
    pub fn start_batch(&mut self, version: PolicyVersion) {
        self.current = version;
        if let Some(t) = &mut self.slots {
            t.start_version(version);
        }
    }

    /// Decides on a chunk collected with `version` by the actor of `run_id`
    /// (sync mode: for the slot group `group`), counting an accepted one
    /// into the batch.
    pub fn decide(
        &mut self,
        version: PolicyVersion,
        run_id: u64,
        group: Option<SlotGroup>,
    ) -> Decision {
        if version > self.current {
            return Decision::Future(self.current);
        }
        let Some(table) = &mut self.slots else {
            return if self.staleness.accepts(version, self.current) {
                Decision::Accept { want_more: true }
            } else {
                Decision::Stale
            };
        };
        let Some(g) = group else {
            return Decision::NotHeld(None);
        };
        match table.deliver(run_id, g, version) {
            Delivery::Accept { .. } => Decision::Accept { want_more: false },
            Delivery::Stale => Decision::Stale,
            Delivery::NotHeld => Decision::NotHeld(Some(g)),
        }
    }

    /// At dequeue: the versions a chunk of `version` lags the current one,
    /// or `None` when it has aged past the staleness bound.
    pub fn lag_at_dequeue(&self, version: PolicyVersion) -> Option<u64> {
        self.staleness
            .accepts(version, self.current)
            .then(|| self.current.0 - version.0)
    }

    /// Records a join's run id (the oldest beyond [`KNOWN_RUNS`] is
    /// forgotten) and returns the join's index (0 for the first).
    pub fn join(&mut self, run_id: u64) -> u64 {
        if self.runs.insert(run_id) {
            self.order.push_back(run_id);
        }
        while self.order.len() > KNOWN_RUNS {
            if let Some(old) = self.order.pop_front() {
                self.runs.remove(&old);
            }
        }
        self.joins += 1;
        self.joins - 1
    }

    /// A join gave out `run_id` (and it is still remembered).
    pub fn knows(&self, run_id: u64) -> bool {
        self.runs.contains(&run_id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const V0: PolicyVersion = PolicyVersion(0);
    const V1: PolicyVersion = PolicyVersion(1);
    const V2: PolicyVersion = PolicyVersion(2);

    #[test]
    fn sync_takes_one_chunk_per_group_and_version() {
        let mut i = Intake::new(StalenessPolicy::Sync, 32);
        let now = std::time::Instant::now();
        let held = |i: &mut Intake, run| i.slots_mut().unwrap().join(run, 16, now)[0].group;
        let (a, b) = (held(&mut i, 1), held(&mut i, 2));
        assert_eq!(
            i.decide(V0, 1, Some(a)),
            Decision::Accept { want_more: false }
        );
        assert_eq!(i.decide(V0, 1, Some(a)), Decision::Stale, "a second chunk");
        assert_eq!(i.decide(V0, 1, Some(b)), Decision::NotHeld(Some(b)));
        assert_eq!(i.decide(V0, 2, None), Decision::NotHeld(None));
        assert_eq!(
            i.decide(V0, 2, Some(b)),
            Decision::Accept { want_more: false }
        );
        assert!(i.slots().unwrap().complete());
        i.start_batch(V1);
        assert_eq!(i.decide(V0, 1, Some(a)), Decision::Stale, "an old version");
        assert_eq!(i.decide(V2, 1, Some(a)), Decision::Future(V1));
        assert_eq!(
            i.decide(V1, 1, Some(a)),
            Decision::Accept { want_more: false }
        );
    }

    #[test]
    fn async_accepts_up_to_the_lag_and_always_wants_more() {
        let mut i = Intake::new(StalenessPolicy::Async { max_policy_lag: 1 }, 32);
        assert!(i.slots().is_none(), "async mode has no slots");
        i.start_batch(V2);
        assert_eq!(i.decide(V1, 1, None), Decision::Accept { want_more: true });
        assert_eq!(i.decide(V2, 1, None), Decision::Accept { want_more: true });
        assert_eq!(i.decide(V0, 1, None), Decision::Stale);
        assert_eq!(i.lag_at_dequeue(V1), Some(1));
        assert_eq!(i.lag_at_dequeue(V0), None);
    }

    #[test]
    fn joins_are_indexed_and_the_oldest_run_ids_forgotten() {
        let mut i = Intake::new(StalenessPolicy::Sync, 32);
        assert_eq!(i.join(7), 0);
        assert_eq!(i.join(8), 1);
        assert!(i.knows(7) && i.knows(8) && !i.knows(9));
        for id in 100..100 + KNOWN_RUNS as u64 {
            i.join(id);
        }
        assert!(!i.knows(7) && !i.knows(8));
        assert!(i.knows(100 + KNOWN_RUNS as u64 - 1));
    }
}
