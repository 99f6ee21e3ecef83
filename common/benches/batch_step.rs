//! Stepping a batch of 32 environments with random valid actions, tracker
//! update and joint-input encoding included (what an actor runs per step).
//! Throughput is reported in environment steps per second.
//!
//! `cargo bench -p dialnav-common --bench batch_step`

use std::hint::black_box;
use std::sync::Arc;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use dialnav_common::env::batch::EnvBatch;
use dialnav_common::env::input::InputKind;
use dialnav_common::env::sim::Sim;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

const ENVS: usize = 32;
/// Batch steps per measured iteration (so one iteration is 32 × 1000 env steps).
const STEPS: usize = 1000;

fn batch_step(c: &mut Criterion) {
    let sim = Arc::new(Sim::paper());
    let num_actions = sim.actions().len() as u32;
    let mut group = c.benchmark_group("env_batch");
    group.throughput(Throughput::Elements((ENVS * STEPS) as u64));
    for kind in [InputKind::Joint, InputKind::DpP] {
        let mut batch = EnvBatch::new(sim.clone(), kind, ENVS, 1);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let mut actions = vec![0u32; ENVS];
        group.bench_function(format!("step_32_envs_{kind:?}_random_actions"), |b| {
            b.iter(|| {
                for _ in 0..STEPS {
                    for a in &mut actions {
                        *a = rng.random_range(0..num_actions);
                    }
                    batch.step(&actions).expect("valid actions");
                    black_box(batch.obs());
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, batch_step);
criterion_main!(benches);
