//! Where one RecurrentPPO update's time goes, and how close it comes to the
//! machine's compute bound: for f32 and bf16, on 2 torch threads, on 1, and
//! with the actor's and the critic's passes at once on two threads of one
//! (`ppo.parallel_networks`), the mean seconds per update of each phase
//! (`UpdatePhases`: preparation, each network's forward and backward, the
//! optimizer step), the update's matrix-product FLOPs (`flops::update_flops`)
//! per second, and that rate against the bound of the same precision on the
//! same cores — the best 2048³ matrix product measured here between every
//! round of updates (on two cores the faster of one product on two threads
//! and two at once on one thread each, whichever the layout). Variants alternate
//! update by update (one warm-up each), each update on a rollout it has not
//! seen, collected untimed. The paper's hyperparameters (10 epochs over a
//! 32 × 128 rollout, minibatch 4096). Run it on an idle machine. Last, what
//! the rollouts asked of the LSTM under each padding segment method: fused
//! calls, padding, steps one after the other.
//!
//! `cargo bench -p dialnav-learner --bench update_phases`
//! (`DIALNAV_BENCH_UPDATES=N` timed updates per variant, 4 when unset;
//! `DIALNAV_BENCH_FILTER=TEXT` only the variants whose name holds TEXT;
//! `DIALNAV_BENCH_SEQUENCES=bucketed,chunked` each variant with each of
//! these `ppo.sequence` methods, alternated too — the default's alone when
//! unset;
//! `DIALNAV_BENCH_JSON=FILE` also writes the table as JSON, for
//! `scripts/bench-contention`; a relative FILE is taken from `learner/`,
//! where cargo runs benches).

use std::sync::{Arc, Barrier};
use std::time::Instant;

use dialnav_common::agent::policy::PolicyConfig;
use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker};
use dialnav_common::agent::sequence::{SegmentPlan, SequenceMethod, plan_buckets, plan_chunks};
use dialnav_common::env::input::{InputKind, RunShape};
use dialnav_common::env::sim::Sim;
use dialnav_learner::flops::update_flops;
use dialnav_learner::ppo::PpoConfig;
use dialnav_learner::train::{Learner, UpdatePhases};
use serde::Deserialize;
use serde::de::IntoDeserializer;
use tch::{Device, Kind, Tensor};

/// One way of running the update.
struct Variant {
    name: String,
    ppo: PpoConfig,
    learner: Learner,
    /// Seconds of each timed update, and its phases.
    runs: Vec<(f64, UpdatePhases)>,
}

/// What the bench's rollouts ask of the LSTM under each segment method
/// that pads (one network pass over a whole rollout, the paper's
/// minibatch): fused calls, padded row-steps against the valid ones, and
/// steps run one after the other — summed over the rollouts.
#[derive(Default)]
struct Plans {
    rollouts: usize,
    valid: usize,
    /// (calls, padded row-steps, steps one after the other) of one bucket,
    /// the least-cost buckets, and the time chunks.
    padded: [(usize, usize, usize); 3],
}

impl Plans {
    fn add(&mut self, starts: &[bool], t_len: usize, b: usize) {
        let plan = SegmentPlan::new(starts, t_len, b);
        let lengths: Vec<usize> = plan.segments.iter().map(|s| s.2).collect();
        let buckets = plan_buckets(&lengths, t_len);
        let chunks = plan_chunks(&plan.batch_sizes, t_len);
        let one = (1, plan.max_len * plan.segments.len(), plan.max_len);
        let bucketed = (
            buckets.len(),
            buckets.iter().map(|b| b.len * b.rows).sum(),
            buckets.iter().map(|b| b.len).sum(),
        );
        let chunked = (
            chunks.len(),
            chunks.iter().map(|c| c.len * c.rows).sum(),
            chunks.iter().map(|c| c.len).sum(),
        );
        for (total, (calls, padded, steps)) in self.padded.iter_mut().zip([one, bucketed, chunked])
        {
            total.0 += calls;
            total.1 += padded;
            total.2 += steps;
        }
        self.rollouts += 1;
        self.valid += t_len * b;
    }

    fn print(&self) {
        let n = self.rollouts.max(1) as f64;
        println!();
        println!(
            "LSTM calls per network pass over a rollout (mean of the bench's {} rollouts):",
            self.rollouts
        );
        println!();
        println!(
            "| `ppo.sequence` | fused calls | padded row-steps / valid | steps one after the other |"
        );
        println!("| --- | --- | --- | --- |");
        for (name, (calls, padded, steps)) in
            ["padded", "bucketed", "chunked"].iter().zip(self.padded)
        {
            println!(
                "| {name} | {:.1} | {:.3} | {:.0} |",
                calls as f64 / n,
                padded as f64 / self.valid.max(1) as f64,
                steps as f64 / n
            );
        }
    }
}

/// The best rate, in FLOP/s, of a 2048³ matrix product in `kind` on
/// `threads` torch threads, or of `at_once` such products started together
/// (a barrier before each) on as many threads of `threads` torch threads
/// each: the fastest of a few repetitions, a repetition of products at once
/// lasting until the last of them ends.
fn gemm_bound(kind: Kind, threads: i32, at_once: usize) -> f64 {
    const N: i64 = 2048;
    const REPETITIONS: usize = 4;
    let barrier = Barrier::new(at_once);
    let one = || -> Vec<f64> {
        tch::set_num_threads(threads);
        let a = Tensor::randn([N, N], (Kind::Float, Device::Cpu)).to_kind(kind);
        let b = Tensor::randn([N, N], (Kind::Float, Device::Cpu)).to_kind(kind);
        let _ = a.matmul(&b);
        (0..REPETITIONS)
            .map(|_| {
                barrier.wait();
                let start = Instant::now();
                let _ = a.matmul(&b);
                start.elapsed().as_secs_f64()
            })
            .collect()
    };
    let per_thread: Vec<Vec<f64>> = if at_once == 1 {
        vec![one()]
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..at_once).map(|_| s.spawn(one)).collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("a matrix-product thread"))
                .collect()
        })
    };
    let fastest = (0..REPETITIONS)
        .map(|r| per_thread.iter().map(|t| t[r]).fold(0.0, f64::max))
        .fold(f64::INFINITY, f64::min);
    at_once as f64 * 2.0 * (N * N * N) as f64 / fastest
}

/// The compute bound of `kind` on the cores a variant uses: one core's
/// for one thread; for two (two torch threads, or the two networks at once
/// on one each) the faster of a product on two threads and two products at
/// once on one thread each.
fn bound(kind: Kind, cores: i32) -> f64 {
    if cores == 1 {
        gemm_bound(kind, 1, 1)
    } else {
        gemm_bound(kind, cores, 1).max(gemm_bound(kind, 1, cores as usize))
    }
}

fn main() {
    let updates: usize = std::env::var("DIALNAV_BENCH_UPDATES")
        .ok()
        .and_then(|n| n.parse().ok())
        .unwrap_or(4);
    let sim = Arc::new(Sim::paper());
    let shape = RunShape::new(InputKind::Joint, &sim);
    let policy = PolicyConfig::default();
    let base = PpoConfig::default();
    let new_learner = |ppo: &PpoConfig| {
        Learner::new(
            &policy,
            ppo,
            shape.input_dim,
            shape.num_actions,
            0,
            Device::Cpu,
        )
    };
    let mut worker = RolloutWorker::new(
        sim.clone(),
        InputKind::Joint,
        &policy,
        base.num_envs,
        base.n_steps,
        0,
    );
    worker
        .set_weights(PolicyVersion(0), &new_learner(&base).model().to_flat())
        .expect("the bench's own weights");
    let filter = std::env::var("DIALNAV_BENCH_FILTER").unwrap_or_default();
    let sequences: Vec<SequenceMethod> = match std::env::var("DIALNAV_BENCH_SEQUENCES") {
        Err(_) => vec![base.sequence],
        Ok(list) => list
            .split(',')
            .map(|name| {
                SequenceMethod::deserialize(name.trim().into_deserializer()).unwrap_or_else(
                    |e: serde::de::value::Error| {
                        eprintln!("update_phases: DIALNAV_BENCH_SEQUENCES: {e}");
                        std::process::exit(2);
                    },
                )
            })
            .collect(),
    };
    let mut variants = Vec::new();
    for (sequence, bf16, (threads, parallel)) in sequences.iter().flat_map(|&sequence| {
        [false, true].into_iter().flat_map(move |bf16| {
            [(2, false), (1, false), (2, true)]
                .into_iter()
                .map(move |layout| (sequence, bf16, layout))
        })
    }) {
        let ppo = PpoConfig {
            bf16: bf16.into(),
            torch_threads: threads,
            parallel_networks: parallel,
            sequence,
            ..base.clone()
        };
        let layout = if parallel {
            "actor ∥ critic, 1 thread each".to_string()
        } else {
            format!("{threads} thread{}", if threads == 1 { "" } else { "s" })
        };
        let precision = dialnav_learner::ppo::precision_name(bf16);
        let name = if sequences.len() > 1 {
            format!("{precision}, {layout}, {sequence:?}")
        } else {
            format!("{precision}, {layout}")
        };
        if !name.contains(&filter) {
            continue;
        }
        variants.push(Variant {
            name,
            learner: new_learner(&ppo),
            ppo,
            runs: Vec::new(),
        });
    }
    let flops = update_flops(&policy, &base, shape.input_dim, shape.num_actions);
    eprintln!(
        "update_phases: {} variants × (1 warm-up + {updates}) updates, alternated; {:.1} GFLOP of matrix products per update",
        variants.len(),
        flops / 1e9
    );
    let kind_of = |v: &Variant| {
        if v.learner.model().bf16() {
            Kind::BFloat16
        } else {
            Kind::Float
        }
    };
    // The bound of each (precision, cores), measured in every round between
    // the updates (the machine drifts), the best kept.
    let mut bounds: Vec<((Kind, i32), f64)> = Vec::new();
    for v in &variants {
        let key = (kind_of(v), v.ppo.torch_threads);
        if !bounds.iter().any(|(k, _)| *k == key) {
            bounds.push((key, 0.0));
        }
    }
    let mut plans = Plans::default();
    for round in 0..=updates {
        for v in &mut variants {
            let chunk = worker.collect();
            plans.add(&chunk.episode_starts, base.n_steps, base.num_envs);
            tch::set_num_threads(v.ppo.threads_per_pass());
            let start = Instant::now();
            let stats = v.learner.update(&chunk);
            let seconds = start.elapsed().as_secs_f64();
            if round > 0 {
                v.runs.push((seconds, stats.phases));
            }
            eprintln!("  round {round}/{updates}: {:<36} {seconds:.2} s", v.name);
        }
        for ((kind, cores), best) in &mut bounds {
            *best = best.max(bound(*kind, *cores));
        }
    }
    let bounds: Vec<f64> = variants
        .iter()
        .map(|v| {
            let key = (kind_of(v), v.ppo.torch_threads);
            bounds.iter().find(|(k, _)| *k == key).map_or(0.0, |b| b.1)
        })
        .collect();
    let mut rows = Vec::new();
    println!(
        "| variant | update s | prepare | actor fwd | actor bwd | critic fwd | critic bwd | optimizer | GFLOP/s | bound GFLOP/s | share of bound |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for (v, bound) in variants.iter().zip(&bounds) {
        let n = v.runs.len() as f64;
        let mean = |f: &dyn Fn(&(f64, UpdatePhases)) -> f64| v.runs.iter().map(f).sum::<f64>() / n;
        let seconds = mean(&|r| r.0);
        println!(
            "| {} | {seconds:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} | {:.1} | {:.0} % |",
            v.name,
            mean(&|r| r.1.prepare_seconds),
            mean(&|r| r.1.actor_forward_seconds),
            mean(&|r| r.1.actor_backward_seconds),
            mean(&|r| r.1.critic_forward_seconds),
            mean(&|r| r.1.critic_backward_seconds),
            mean(&|r| r.1.optimizer_seconds),
            flops / seconds / 1e9,
            bound / 1e9,
            100.0 * flops / seconds / bound,
        );
        rows.push(serde_json::json!({
            "variant": v.name,
            "update_seconds": seconds,
            "updates": v.runs.len(),
            "prepare_seconds": mean(&|r| r.1.prepare_seconds),
            "actor_forward_seconds": mean(&|r| r.1.actor_forward_seconds),
            "actor_backward_seconds": mean(&|r| r.1.actor_backward_seconds),
            "critic_forward_seconds": mean(&|r| r.1.critic_forward_seconds),
            "critic_backward_seconds": mean(&|r| r.1.critic_backward_seconds),
            "optimizer_seconds": mean(&|r| r.1.optimizer_seconds),
            "flops_per_update": flops,
            "bound_flops_per_second": bound,
        }));
    }
    plans.print();
    if let Ok(path) = std::env::var("DIALNAV_BENCH_JSON") {
        let text = serde_json::to_string_pretty(&rows).expect("JSON of numbers and names");
        if let Err(e) = std::fs::write(&path, text + "\n") {
            eprintln!("update_phases: cannot write {path}: {e}");
            std::process::exit(1);
        }
    }
}
