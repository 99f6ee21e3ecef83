//! What the learner's benches share.

/// Sets torch's thread count from `DIALNAV_BENCH_THREADS` (1 when unset).
pub fn set_torch_threads() {
    let threads = std::env::var("DIALNAV_BENCH_THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(1);
    tch::set_num_threads(threads);
}
