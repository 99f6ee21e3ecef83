//! One fused LSTM call, forward and backward (input 64, hidden 256, the
//! policy's), for bucket shapes of `L` steps × `rows` segments: what a call
//! costs beyond its row-steps is the `BUCKET_CALL_COST` that
//! `sequence::plan_buckets` weighs against padding.
//!
//! `DIALNAV_BENCH_THREADS=2 cargo bench -p dialnav-learner --bench lstm_call`

mod support;

use criterion::{Criterion, criterion_group, criterion_main};
use tch::{Device, Kind, Tensor};

fn lstm_call(c: &mut Criterion) {
    support::set_torch_threads();
    tch::manual_seed(0);
    let (input, hidden) = (64, 256);
    let params = support::lstm_params(input, hidden, Kind::Float);
    let params: Vec<&Tensor> = params.iter().collect();
    let mut group = c.benchmark_group("lstm_call_forward_backward");
    group.sample_size(20);
    for len in [4i64, 16, 64] {
        for rows in [8i64, 32, 128] {
            let x = Tensor::randn([len, rows, input], (Kind::Float, Device::Cpu));
            let state = Tensor::zeros([1, rows, hidden], (Kind::Float, Device::Cpu));
            group.bench_function(format!("{len} steps x {rows} rows"), |b| {
                b.iter(|| {
                    let (out, _, _) =
                        x.lstm(&[&state, &state], &params, true, 1, 0.0, true, false, false);
                    out.sum(Kind::Float).backward();
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, lstm_call);
criterion_main!(benches);
