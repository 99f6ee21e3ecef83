//! The intake: what the service does with a chunk that passed the wire
//! checks — accept it into the current batch, drop it as stale, or refuse a
//! version the learner never published — and the run ids joins gave out.
//!
//! [`Intake::decide`] is pure bookkeeping (no gRPC, no queue), so the rules
//! of sync and async mode are unit-tested here.

use std::collections::{HashSet, VecDeque};

use dialnav_common::agent::rollout::{PolicyVersion, StalenessPolicy};

/// Run ids the learner remembers (the most recent joins).
pub const KNOWN_RUNS: usize = 4096;

/// What the intake does with a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Counted into the current batch (the caller queues it); `want_more`:
    /// the batch still needs chunks (always true in async mode).
    Accept {
        /// Whether the actor should send another chunk of this version.
        want_more: bool,
    },
    /// Too old a version, or (sync mode) the batch is already full.
    Stale,
    /// A version newer than the learner's current one.
    Future(PolicyVersion),
}

/// The current version, how much of its batch has arrived, and the run ids
/// joins gave out.
#[derive(Debug)]
pub struct Intake {
    staleness: StalenessPolicy,
    batch_target: usize,
    current: PolicyVersion,
    batch_envs: usize,
    runs: HashSet<u64>,
    order: VecDeque<u64>,
    joins: u64,
}

impl Intake {
    /// An intake for batches of `batch_target` environments (`ppo.num_envs`)
    /// under `staleness`, at version 0.
    pub fn new(staleness: StalenessPolicy, batch_target: usize) -> Intake {
        Intake {
            staleness,
            batch_target,
            current: PolicyVersion(0),
            batch_envs: 0,
            runs: HashSet::new(),
            order: VecDeque::new(),
            joins: 0,
        }
    }

    /// The version being collected for.
    pub fn current(&self) -> PolicyVersion {
        self.current
    }

    /// A new batch begins for `version` (a publish, or the ingest
    /// benchmark's next batch).
    pub fn start_batch(&mut self, version: PolicyVersion) {
        self.current = version;
        self.batch_envs = 0;
    }

    /// Decides on a chunk of `num_envs` environments collected with
    /// `version`, counting an accepted one into the batch.
    pub fn decide(&mut self, version: PolicyVersion, num_envs: usize) -> Decision {
        let sync = self.staleness == StalenessPolicy::Sync;
        if version > self.current {
            Decision::Future(self.current)
        } else if !self.staleness.accepts(version, self.current)
            || (sync && self.batch_envs >= self.batch_target)
        {
            Decision::Stale
        } else {
            self.batch_envs += num_envs;
            Decision::Accept {
                want_more: !sync || self.batch_envs < self.batch_target,
            }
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
    fn sync_fills_the_batch_then_drops_the_rest_as_stale() {
        let mut i = Intake::new(StalenessPolicy::Sync, 32);
        assert_eq!(i.decide(V0, 16), Decision::Accept { want_more: true });
        assert_eq!(i.decide(V0, 16), Decision::Accept { want_more: false });
        assert_eq!(i.decide(V0, 16), Decision::Stale);
        i.start_batch(V1);
        assert_eq!(i.decide(V0, 16), Decision::Stale, "an old version");
        assert_eq!(i.decide(V2, 16), Decision::Future(V1));
        assert_eq!(i.decide(V1, 32), Decision::Accept { want_more: false });
    }

    #[test]
    fn async_accepts_up_to_the_lag_and_always_wants_more() {
        let mut i = Intake::new(StalenessPolicy::Async { max_policy_lag: 1 }, 32);
        i.start_batch(V2);
        assert_eq!(i.decide(V1, 32), Decision::Accept { want_more: true });
        assert_eq!(i.decide(V2, 32), Decision::Accept { want_more: true });
        assert_eq!(i.decide(V0, 32), Decision::Stale);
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
