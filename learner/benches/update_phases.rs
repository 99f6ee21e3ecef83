//! Where one RecurrentPPO update's time goes, and how close it comes to the
//! machine's compute bound: for f32 and bf16, on 2 torch threads, on 1, and
//! with the actor's and the critic's passes at once on two threads of one
//! (`ppo.parallel_networks`), the mean seconds per update of each phase
//! (`UpdatePhases`: preparation, each network's forward and backward, the
//! optimizer step), the update's matrix-product FLOPs (`flops::update_flops`)
//! per second, and that rate against the bound of the same precision on the
//! same cores — the best of a few 2048³ matrix products, measured here (two
//! at once, one per thread, for the parallel layout). Variants alternate
//! update by update (one warm-up each), each update on a rollout it has not
//! seen, collected untimed. The paper's hyperparameters (10 epochs over a
//! 32 × 128 rollout, minibatch 4096). Run it on an idle machine.
//!
//! `cargo bench -p dialnav-learner --bench update_phases`
//! (`DIALNAV_BENCH_UPDATES=N` timed updates per variant, 4 when unset;
//! `DIALNAV_BENCH_FILTER=TEXT` only the variants whose name holds TEXT;
//! `DIALNAV_BENCH_JSON=FILE` also writes the table as JSON, for
//! `scripts/bench-contention`).

use std::sync::Arc;
use std::time::Instant;

use dialnav_common::agent::policy::PolicyConfig;
use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker};
use dialnav_common::env::input::{InputKind, RunShape};
use dialnav_common::env::sim::Sim;
use dialnav_learner::flops::update_flops;
use dialnav_learner::ppo::PpoConfig;
use dialnav_learner::train::{Learner, UpdatePhases};
use tch::{Device, Kind, Tensor};

/// One way of running the update.
struct Variant {
    name: String,
    ppo: PpoConfig,
    learner: Learner,
    /// Seconds of each timed update, and its phases.
    runs: Vec<(f64, UpdatePhases)>,
}

/// The best rate, in FLOP/s, of a 2048³ matrix product in `kind` on
/// `threads` torch threads, or of `at_once` such products on as many
/// threads of one torch thread each.
fn gemm_bound(kind: Kind, threads: i32, at_once: usize) -> f64 {
    const N: i64 = 2048;
    let one = || {
        tch::set_num_threads(threads);
        let a = Tensor::randn([N, N], (Kind::Float, Device::Cpu)).to_kind(kind);
        let b = Tensor::randn([N, N], (Kind::Float, Device::Cpu)).to_kind(kind);
        let _ = a.matmul(&b);
        (0..3)
            .map(|_| {
                let start = Instant::now();
                let _ = a.matmul(&b);
                start.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    };
    let seconds = if at_once == 1 {
        one()
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..at_once).map(|_| s.spawn(one)).collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("a matrix-product thread"))
                .fold(0.0, f64::max)
        })
    };
    at_once as f64 * 2.0 * (N * N * N) as f64 / seconds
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
    let mut variants = Vec::new();
    for bf16 in [false, true] {
        for (threads, parallel) in [(2, false), (1, false), (2, true)] {
            let ppo = PpoConfig {
                bf16: bf16.into(),
                torch_threads: threads,
                parallel_networks: parallel,
                ..base.clone()
            };
            let layout = if parallel {
                "actor ∥ critic, 1 thread each".to_string()
            } else {
                format!("{threads} thread{}", if threads == 1 { "" } else { "s" })
            };
            let precision = dialnav_learner::ppo::precision_name(bf16);
            let name = format!("{precision}, {layout}");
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
    }
    let flops = update_flops(&policy, &base, shape.input_dim, shape.num_actions);
    eprintln!(
        "update_phases: {} variants × (1 warm-up + {updates}) updates, alternated; {:.1} GFLOP of matrix products per update",
        variants.len(),
        flops / 1e9
    );
    for round in 0..=updates {
        for v in &mut variants {
            let chunk = worker.collect();
            tch::set_num_threads(v.ppo.threads_per_pass());
            let start = Instant::now();
            let stats = v.learner.update(&chunk);
            let seconds = start.elapsed().as_secs_f64();
            if round > 0 {
                v.runs.push((seconds, stats.phases));
            }
            eprintln!("  round {round}/{updates}: {:<36} {seconds:.2} s", v.name);
        }
    }
    let bounds: Vec<f64> = variants
        .iter()
        .map(|v| {
            let kind = if v.learner.model().bf16() {
                Kind::BFloat16
            } else {
                Kind::Float
            };
            if v.ppo.networks_in_parallel() {
                gemm_bound(kind, 1, 2)
            } else {
                gemm_bound(kind, v.ppo.torch_threads, 1)
            }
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
    if let Ok(path) = std::env::var("DIALNAV_BENCH_JSON") {
        let text = serde_json::to_string_pretty(&rows).expect("JSON of numbers and names");
        if let Err(e) = std::fs::write(&path, text + "\n") {
            eprintln!("update_phases: cannot write {path}: {e}");
            std::process::exit(1);
        }
    }
}
