//! One RecurrentPPO update (the paper's hyperparameters: 10 epochs over a
//! 32 × 128 rollout, minibatch 4096) for each exact way of running the LSTM
//! over sequences cut by episode starts, on a rollout of the untrained joint
//! policy (short episodes: the hardest case for segment-based methods),
//! each update on a rollout it has not seen (collected untimed), as in
//! training: the bucket shapes change from update to update.
//! The layout is `PpoConfig`'s default, as in `learner local`: the actor's
//! passes on the bench's thread and the critic's at the same time on their
//! own, one torch thread each (`ppo.torch_threads = 2`, split between the
//! networks). `DIALNAV_BENCH_THREADS=N` gives the bench's thread, so the
//! actor's passes, N torch threads (1 when unset); the critic's keeps one.
//!
//! `cargo bench -p dialnav-learner --bench update`

mod support;

use std::sync::Arc;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use dialnav_common::agent::policy::PolicyConfig;
use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker};
use dialnav_common::agent::sequence::SequenceMethod;
use dialnav_common::env::input::InputKind;
use dialnav_common::env::sim::Sim;
use dialnav_learner::train::ppo::PpoConfig;
use dialnav_learner::train::update::Learner;
use tch::Device;

fn update(c: &mut Criterion) {
    support::set_torch_threads();
    let sim = Arc::new(Sim::paper());
    let policy = PolicyConfig::default();
    let base = PpoConfig::default();
    let probe = Learner::new(&policy, &base, 79, 20, 0, Device::Cpu);
    let mut worker = RolloutWorker::new(
        sim,
        InputKind::Joint,
        &policy,
        base.num_envs,
        base.n_steps,
        0,
    );
    worker
        .set_weights(PolicyVersion(0), &probe.model().to_flat())
        .unwrap();
    let episodes = worker.collect().episodes.len();
    let mut group = c.benchmark_group("ppo_update_32x128_10_epochs");
    group.sample_size(10);
    let variants = [
        (SequenceMethod::Chunked, false),
        (SequenceMethod::Chunked, true),
        (SequenceMethod::Bucketed, false),
        (SequenceMethod::Bucketed, true),
        (SequenceMethod::Packed, false),
        (SequenceMethod::Padded, false),
        (SequenceMethod::StepLoop, false),
    ];
    for (method, bf16) in variants {
        let ppo = PpoConfig {
            sequence: method,
            bf16: bf16.into(),
            ..base.clone()
        };
        let mut learner = Learner::new(&policy, &ppo, 79, 20, 0, Device::Cpu);
        let precision = dialnav_learner::train::ppo::precision_name(bf16);
        group.bench_function(
            format!("{method:?} {precision} (about {episodes} episodes end in a rollout)"),
            |b| {
                b.iter_batched(
                    || worker.collect(),
                    |chunk| learner.update(&chunk),
                    BatchSize::PerIteration,
                )
            },
        );
    }
    group.finish();
}

criterion_group!(benches, update);
criterion_main!(benches);
