//! Episode seeds: evaluation seeds and training seeds are disjoint by
//! construction (the top bit is set on every evaluation seed and clear on
//! every training seed), so no training episode is ever an evaluation one.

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
}
