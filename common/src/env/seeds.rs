//! Episode seeds: evaluation seeds and training seeds are disjoint by
//! construction (the top bit is set on every evaluation seed and clear on
//! every training seed), so no training episode is ever an evaluation one.
//!
//! Training seeds come in streams, one per env slot: slot `s` of a run in
//! its `g`-th assignment ([`SlotGroup::generation`]) plays the episodes
//! [`slot_episode_seed`]`(run, s, g, k)` for k = 0, 1, … and samples its
//! actions from [`slot_sampling_seed`]`(run, s, g)`. Local mode's
//! environment i is slot i in generation 0; in `serve`'s sync mode which
//! actor holds a slot does not change what the slot simulates.

/// The bit that marks an evaluation seed.
pub const EVAL_BIT: u64 = 1 << 63;

/// SplitMix64's output function: a bijective mix of 64 bits.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of evaluation episode `episode` of the evaluation set `eval_seed`.
pub fn eval_episode_seed(eval_seed: u64, episode: u64) -> u64 {
    EVAL_BIT | (mix64(mix64(eval_seed ^ 0x6576_616c) ^ episode) >> 1)
}

/// The seed of the `episode`-th episode of environment `env` in a training
/// run seeded `run_seed`.
pub fn train_episode_seed(run_seed: u64, env: u64, episode: u64) -> u64 {
    (mix64(mix64(mix64(run_seed) ^ env) ^ episode)) >> 1
}

/// A run of env slots one actor simulates as one chunk: slots `first ..
/// first + count`, in their `generation`-th assignment.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
pub struct SlotGroup {
    /// The first slot.
    pub first: usize,
    /// How many slots (the chunk's `num_envs`).
    pub count: usize,
    /// How often these slots were assigned before (their seed streams
    /// depend on it).
    pub generation: u64,
}

impl SlotGroup {
    /// Slots `0 .. count` in generation 0: local mode's environments.
    pub fn first_run(count: usize) -> SlotGroup {
        SlotGroup {
            first: 0,
            count,
            generation: 0,
        }
    }

    /// The slots, in order.
    pub fn slots(self) -> std::ops::Range<usize> {
        self.first..self.first + self.count
    }
}

/// The run seed a generation's streams derive from (`run_seed` itself in
/// generation 0).
fn generation_seed(run_seed: u64, generation: u64) -> u64 {
    if generation == 0 {
        run_seed
    } else {
        mix64(run_seed ^ mix64(generation ^ 0x6765_6e65))
    }
}

/// The seed of the `episode`-th episode slot `slot` plays in its
/// `generation`-th assignment (generation 0: [`train_episode_seed`]).
pub fn slot_episode_seed(run_seed: u64, slot: usize, generation: u64, episode: u64) -> u64 {
    train_episode_seed(generation_seed(run_seed, generation), slot as u64, episode)
}

/// The seed of slot `slot`'s action sampling in its `generation`-th
/// assignment.
pub fn slot_sampling_seed(run_seed: u64, slot: usize, generation: u64) -> u64 {
    mix64(mix64(generation_seed(run_seed, generation) ^ 0x726f_6c6c) ^ slot as u64)
}

/// A second, independent stream derived from an episode seed (for a
/// policy's own randomness, so it never shares the simulator's draws).
pub fn policy_seed(episode_seed: u64) -> u64 {
    mix64(episode_seed ^ 0x706f_6c69_6379)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eval_and_train_seeds_are_disjoint() {
        for i in 0..1000 {
            assert_ne!(eval_episode_seed(0, i) & EVAL_BIT, 0);
            assert_eq!(train_episode_seed(0, i % 32, i) & EVAL_BIT, 0);
        }
        assert_ne!(eval_episode_seed(0, 1), eval_episode_seed(0, 2));
        assert_ne!(eval_episode_seed(0, 1), eval_episode_seed(1, 1));
        assert_ne!(train_episode_seed(1, 0, 5), train_episode_seed(1, 1, 5));
    }

    #[test]
    fn slot_streams_differ_by_slot_and_generation_and_start_from_local_modes() {
        assert_eq!(slot_episode_seed(7, 3, 0, 2), train_episode_seed(7, 3, 2));
        assert_ne!(slot_episode_seed(7, 3, 1, 2), slot_episode_seed(7, 3, 0, 2));
        assert_ne!(slot_episode_seed(7, 3, 1, 2), slot_episode_seed(7, 3, 2, 2));
        assert_eq!(slot_episode_seed(7, 3, 5, 9) & EVAL_BIT, 0);
        assert_ne!(slot_sampling_seed(7, 3, 0), slot_sampling_seed(7, 4, 0));
        assert_ne!(slot_sampling_seed(7, 3, 0), slot_sampling_seed(7, 3, 1));
        assert_ne!(slot_sampling_seed(7, 3, 0), slot_sampling_seed(8, 3, 0));
        let g = SlotGroup {
            first: 4,
            count: 3,
            generation: 1,
        };
        assert_eq!(g.slots(), 4..7);
        assert_eq!(SlotGroup::first_run(5).slots(), 0..5);
    }
}
