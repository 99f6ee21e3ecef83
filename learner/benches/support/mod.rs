//! What the learner's benches share.
#![allow(
    dead_code,
    reason = "each bench compiles this module and uses part of it"
)]

/// Sets torch's thread count from `DIALNAV_BENCH_THREADS` (1 when unset).
pub fn set_torch_threads() {
    let threads = std::env::var("DIALNAV_BENCH_THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(1);
    tch::set_num_threads(threads);
}

/// The fused LSTM's `[4H, in]`, `[4H, H]` weights and two `[4H]` biases
/// in `kind`, leaves that collect gradients, drawn as torch's LSTM draws
/// them (uniform in ±1/√H).
pub fn lstm_params(input: i64, hidden: i64, kind: tch::Kind) -> Vec<tch::Tensor> {
    use tch::{Device, Kind, Tensor};
    let k = 1.0 / (hidden as f64).sqrt();
    [
        vec![4 * hidden, input],
        vec![4 * hidden, hidden],
        vec![4 * hidden],
        vec![4 * hidden],
    ]
    .iter()
    .map(|shape| {
        ((Tensor::rand(shape.as_slice(), (Kind::Float, Device::Cpu)) * 2.0 - 1.0) * k)
            .to_kind(kind)
            .set_requires_grad(true)
    })
    .collect()
}
