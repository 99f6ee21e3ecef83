//! Where one RecurrentPPO update's time goes, and its share of the compute
//! bound, at the paper's hyperparameters (10 epochs over a 32 × 128 rollout,
//! minibatch 4096). Variants: f32 and bf16, each on 2 torch threads, on 1,
//! and with the two networks' passes at once on one thread each
//! (`ppo.parallel_networks`), alternated update by update after a warm-up,
//! each update on a rollout it has not seen. For each: the mean seconds of
//! every phase (`UpdatePhases`) and the matrix-product rate
//! (`flops::update_flops`) against the bound, the best 2048³ product of the
//! same precision on the same cores, measured between rounds. Then what the
//! rollouts ask of the LSTM under each padding method, those fused calls
//! alone against the same bound, and the recurrent product alone. Run it on
//! an idle machine; the figures: docs/RESULTS.md, "Where an update's time
//! goes, and its share of the compute bound".
//!
//! `cargo bench -p dialnav-learner --bench update_phases`, reading:
//! - `DIALNAV_BENCH_UPDATES=N`: timed updates per variant (4 when unset);
//! - `DIALNAV_BENCH_FILTER=TEXT`: only the variants whose name holds TEXT;
//! - `DIALNAV_BENCH_SEQUENCES=bucketed,chunked`: each variant with each of
//!   these `ppo.sequence` methods (the default's alone when unset);
//! - `DIALNAV_BENCH_CALL_COSTS=50,100,…`: the LSTM calls alone also as the
//!   planners make them with each of these call costs, in row-steps;
//! - `DIALNAV_BENCH_JSON=FILE`, `DIALNAV_BENCH_CEILING_JSON=FILE`,
//!   `DIALNAV_BENCH_SEGMENTS_JSON=FILE`: the update table (for
//!   `scripts/bench-contention`), the LSTM calls' table and each rollout's
//!   segment lengths (for `docs/results/update/lstm_alternatives.py`), as
//!   JSON; a relative FILE is taken from `learner/`, where cargo runs
//!   benches.

mod support;

use std::sync::{Arc, Barrier};
use std::time::Instant;

use dialnav_common::agent::policy::PolicyConfig;
use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker};
use dialnav_common::agent::sequence::{
    BUCKET_CALL_COST, CHUNK_CALL_COST, SegmentPlan, SequenceMethod, plan_buckets_costing,
    plan_chunks_costing,
};
use dialnav_common::env::input::{InputKind, RunShape};
use dialnav_common::env::sim::Sim;
use dialnav_learner::train::flops::update_flops;
use dialnav_learner::train::ppo::PpoConfig;
use dialnav_learner::train::update::{Learner, UpdatePhases, critic_thread, run_both};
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
/// steps one after the other — summed over the rollouts.
#[derive(Default)]
struct Plans {
    rollouts: usize,
    valid: usize,
    /// (calls, padded row-steps, steps one after the other) of one bucket,
    /// the least-cost buckets, and the time chunks.
    padded: [(usize, usize, usize); 3],
    /// Each rollout's segment lengths, longest first.
    lengths: Vec<Vec<usize>>,
    /// Each rollout's count of segments longer than each step (the
    /// segment plan's `batch_sizes`).
    running: Vec<Vec<i64>>,
}

/// What a fused call costs, in row-steps, in the planner of `sequence`
/// (buckets or chunks).
fn call_cost(sequence: SequenceMethod) -> usize {
    match sequence {
        SequenceMethod::Chunked => CHUNK_CALL_COST,
        _ => BUCKET_CALL_COST,
    }
}

/// The fused calls, `(steps, rows)`, that `sequence`'s planner makes of a
/// rollout's segments with a call costing `cost` row-steps: the least-cost
/// buckets, or the time chunks.
fn planned_calls(
    sequence: SequenceMethod,
    (lengths, running): (&[usize], &[i64]),
    t_len: usize,
    cost: usize,
) -> Vec<(i64, i64)> {
    match sequence {
        SequenceMethod::Chunked => plan_chunks_costing(running, t_len, cost)
            .iter()
            .map(|c| (c.len as i64, c.rows as i64))
            .collect(),
        _ => plan_buckets_costing(lengths, t_len, cost)
            .iter()
            .map(|b| (b.len as i64, b.rows as i64))
            .collect(),
    }
}

impl Plans {
    fn add(&mut self, starts: &[bool], t_len: usize, b: usize) {
        let plan = SegmentPlan::new(starts, t_len, b);
        let lengths: Vec<usize> = plan.segments.iter().map(|s| s.2).collect();
        let one = (1, plan.max_len * plan.segments.len(), plan.max_len);
        let [bucketed, chunked] = [SequenceMethod::Bucketed, SequenceMethod::Chunked].map(|m| {
            let calls = planned_calls(m, (&lengths, &plan.batch_sizes), t_len, call_cost(m));
            (
                calls.len(),
                calls.iter().map(|(l, r)| (l * r) as usize).sum(),
                calls.iter().map(|&(l, _)| l as usize).sum(),
            )
        });
        for (total, (calls, padded, steps)) in self.padded.iter_mut().zip([one, bucketed, chunked])
        {
            total.0 += calls;
            total.1 += padded;
            total.2 += steps;
        }
        self.lengths.push(lengths);
        self.running.push(plan.batch_sizes);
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

/// Seconds of one network pass's fused LSTM calls with nothing around
/// them: for each `(steps, rows)` of `calls`, forward from a zero state on
/// a random input whose gradient is asked for (as the MLP output's is),
/// then backward from the outputs' sum.
fn lstm_pass(params: &[Tensor], calls: &[(i64, i64)], input: i64, hidden: i64, kind: Kind) -> f64 {
    let inputs: Vec<(Tensor, Tensor)> = calls
        .iter()
        .map(|&(len, rows)| {
            (
                Tensor::randn([len, rows, input], (Kind::Float, Device::Cpu))
                    .to_kind(kind)
                    .set_requires_grad(true),
                Tensor::zeros([1, rows, hidden], (kind, Device::Cpu)),
            )
        })
        .collect();
    let params: Vec<&Tensor> = params.iter().collect();
    let start = Instant::now();
    for (x, state) in &inputs {
        let (out, _, _) = x.lstm(&[state, state], &params, true, 1, 0.0, true, false, false);
        out.sum(Kind::Float).backward();
    }
    start.elapsed().as_secs_f64()
}

/// Mean seconds of [`lstm_pass`] over `passes` (one rollout's calls each),
/// after all of them once as a warm-up: on this thread alone, or with
/// `at_once` above 1 on this thread and on `helper` at the same time (each with
/// its own weights), as the update runs the actor's and the critic's passes
/// ([`run_both`]), a pass lasting until the later of the two ends. Both
/// threads are long-lived and on one torch thread each, as the update's
/// are: a thread started for the measurement would begin with cold oneDNN
/// and allocator caches.
fn lstm_passes(
    passes: &[Vec<(i64, i64)>],
    (input, hidden): (i64, i64),
    kind: Kind,
    at_once: usize,
    helper: &rayon::ThreadPool,
) -> f64 {
    let first = support::lstm_params(input, hidden, kind);
    // The helper's weights, moved to it for each pass and back.
    let mut second = (at_once > 1).then(|| support::lstm_params(input, hidden, kind));
    tch::set_num_threads(1);
    let mut pass = |calls: &[(i64, i64)]| -> f64 {
        let Some(weights) = second.take() else {
            return lstm_pass(&first, calls, input, hidden, kind);
        };
        let (mine, (theirs, weights)) = run_both(
            Some(helper),
            || lstm_pass(&first, calls, input, hidden, kind),
            move || (lstm_pass(&weights, calls, input, hidden, kind), weights),
        );
        second = Some(weights);
        mine.max(theirs)
    };
    for calls in passes {
        pass(calls);
    }
    passes.iter().map(|calls| pass(calls)).sum::<f64>() / passes.len() as f64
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

/// The best [`bound`] measured so far of each (precision, cores): the
/// machine drifts, so the bench measures the bounds again between rounds.
#[derive(Default)]
struct Bounds(Vec<((Kind, i32), f64)>);

impl Bounds {
    /// Measures the bound of `kind` on `cores` once more; keeps the best.
    fn measure(&mut self, kind: Kind, cores: i32) {
        let b = bound(kind, cores);
        match self.0.iter_mut().find(|(k, _)| *k == (kind, cores)) {
            Some((_, best)) => *best = best.max(b),
            None => self.0.push(((kind, cores), b)),
        }
    }

    /// The best bound of `kind` on `cores`, if measured.
    fn get(&self, kind: Kind, cores: i32) -> Option<f64> {
        self.0
            .iter()
            .find(|(k, _)| *k == (kind, cores))
            .map(|b| b.1)
    }
}

/// The comma-separated items of the environment variable `var`, each
/// trimmed and read by `parse`, if it is set; exits with a message naming
/// the variable if an item does not read.
fn env_list<T>(var: &str, parse: impl Fn(&str) -> Result<T, String>) -> Option<Vec<T>> {
    let list = std::env::var(var).ok()?;
    Some(
        list.split(',')
            .map(|item| {
                parse(item.trim()).unwrap_or_else(|e| {
                    eprintln!("update_phases: {var}: {e}");
                    std::process::exit(2);
                })
            })
            .collect(),
    )
}

/// Writes `value` as pretty JSON to the file the environment variable `var`
/// names, if it is set; exits with a message if it cannot.
fn write_json_to(var: &str, value: &impl serde::Serialize) {
    if let Ok(path) = std::env::var(var) {
        let text = serde_json::to_string_pretty(value).expect("JSON of numbers and names");
        if let Err(e) = std::fs::write(&path, text + "\n") {
            eprintln!("update_phases: cannot write {path}: {e}");
            std::process::exit(1);
        }
    }
}

/// One way of running a network pass's fused LSTM calls alone.
struct Calls {
    sequence: SequenceMethod,
    /// The planner's call cost, in row-steps.
    cost: usize,
    kind: Kind,
    /// 1, or 2 at once (as the actor's and the critic's passes).
    at_once: usize,
    /// Each rollout's calls, `(steps, rows)`.
    passes: Vec<Vec<(i64, i64)>>,
    /// Mean seconds per pass, one per round.
    seconds: Vec<f64>,
}

/// The ceiling that the fused LSTM kernel sets: each padding method's calls
/// from the bench's first rollouts, planned with each of `costs` (each
/// method's own call cost when empty), run alone ([`lstm_passes`]) in f32
/// and bf16, on one thread and two at once, three rounds alternated, the
/// bound measured in every round (best kept); beside each, for the method's
/// own cost, the update's actor pass (forward and backward, per epoch and
/// minibatch) of the variant with the same method, precision and layout,
/// where there is one. Prints the table; returns its rows.
fn lstm_ceiling(
    plans: &Plans,
    sequences: &[SequenceMethod],
    costs: &[usize],
    variants: &[Variant],
    base: &PpoConfig,
) -> Vec<serde_json::Value> {
    const ROLLOUTS: usize = 8;
    const ROUNDS: usize = 3;
    let policy = PolicyConfig::default();
    let (input, hidden) = (policy.mlp_hidden as f64, policy.hidden as f64);
    let rows = (base.n_steps * base.num_envs) as f64;
    // Forward and backward (with the input's gradient) of every valid row-step.
    let flops_per_pass = 3.0 * 2.0 * 4.0 * hidden * (input + hidden) * rows;
    let rollouts = plans.lengths.len().min(ROLLOUTS);
    let mut configs = Vec::new();
    for &sequence in sequences {
        if !matches!(sequence, SequenceMethod::Bucketed | SequenceMethod::Chunked) {
            continue;
        }
        let own = [call_cost(sequence)];
        for &cost in if costs.is_empty() { &own[..] } else { costs } {
            let passes: Vec<Vec<(i64, i64)>> = (0..rollouts)
                .map(|i| {
                    planned_calls(
                        sequence,
                        (&plans.lengths[i], &plans.running[i]),
                        base.n_steps,
                        cost,
                    )
                })
                .collect();
            for kind in [Kind::Float, Kind::BFloat16] {
                for at_once in [1usize, 2] {
                    configs.push(Calls {
                        sequence,
                        cost,
                        kind,
                        at_once,
                        passes: passes.clone(),
                        seconds: Vec::new(),
                    });
                }
            }
        }
    }
    if rollouts == 0 || configs.is_empty() {
        return Vec::new();
    }
    let helper = critic_thread(1).expect("a thread for the second LSTM pass");
    let mut bounds = Bounds::default();
    for round in 0..ROUNDS {
        for c in &mut configs {
            let s = lstm_passes(
                &c.passes,
                (input as i64, hidden as i64),
                c.kind,
                c.at_once,
                &helper,
            );
            eprintln!(
                "  LSTM calls alone, round {round}: {:?} (call cost {}) {:?} ×{}: {s:.4} s",
                c.sequence, c.cost, c.kind, c.at_once
            );
            c.seconds.push(s);
        }
        for kind in [Kind::Float, Kind::BFloat16] {
            for cores in [1, 2] {
                bounds.measure(kind, cores);
            }
        }
    }
    println!();
    println!(
        "The fused LSTM calls of one network pass alone — forward and backward, the shapes of the bench's first {rollouts} rollouts, random inputs; rates on the valid row-steps ({:.2} GFLOP per pass) and on the padded ones, against the bound of the same precision and cores; beside them the update's actor pass (forward and backward per epoch) with the same method, precision and layout:",
        flops_per_pass / 1e9
    );
    println!();
    println!(
        "| `ppo.sequence` | call cost | calls per pass | precision | layout | LSTM calls s per pass | share of bound, valid | share of bound, padded | update's actor pass s | the calls' share of it |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let passes_per_update =
        (base.n_epochs * (base.n_steps * base.num_envs / base.minibatch_size)) as f64;
    let mut out = Vec::new();
    for c in &configs {
        let mean = c.seconds.iter().sum::<f64>() / c.seconds.len() as f64;
        let bound = bounds.get(c.kind, c.at_once as i32).unwrap_or(0.0);
        let n = c.passes.len() as f64;
        let padded = c
            .passes
            .iter()
            .map(|p| p.iter().map(|&(l, r)| (l * r) as f64).sum::<f64>())
            .sum::<f64>()
            / (n * rows);
        let calls = c.passes.iter().map(Vec::len).sum::<usize>() as f64 / n;
        let rate = c.at_once as f64 * flops_per_pass / mean;
        let bf16 = c.kind == Kind::BFloat16;
        let update_pass = variants
            .iter()
            .find(|v| {
                c.cost == call_cost(c.sequence)
                    && v.ppo.sequence == c.sequence
                    && v.learner.model().bf16() == bf16
                    && if c.at_once == 1 {
                        !v.ppo.parallel_networks && v.ppo.torch_threads == 1
                    } else {
                        v.ppo.parallel_networks
                    }
            })
            .map(|v| {
                v.runs
                    .iter()
                    .map(|r| r.1.actor_forward_seconds + r.1.actor_backward_seconds)
                    .sum::<f64>()
                    / (v.runs.len() as f64 * passes_per_update)
            });
        let layout = if c.at_once == 1 {
            "1 thread"
        } else {
            "two at once, 1 thread each"
        };
        let precision = dialnav_learner::train::ppo::precision_name(bf16);
        println!(
            "| {:?} | {} | {calls:.1} | {precision} | {layout} | {mean:.4} | {:.0} % | {:.0} % | {} | {} |",
            c.sequence,
            c.cost,
            100.0 * rate / bound,
            100.0 * rate * padded / bound,
            update_pass.map_or("–".into(), |p| format!("{p:.4}")),
            update_pass.map_or("–".into(), |p| format!("{:.0} %", 100.0 * mean / p)),
        );
        out.push(serde_json::json!({
            "sequence": format!("{:?}", c.sequence),
            "call_cost": c.cost,
            "calls_per_pass": calls,
            "precision": precision,
            "at_once": c.at_once,
            "lstm_seconds_per_pass": mean,
            "rounds": c.seconds,
            "valid_flops_per_pass": flops_per_pass,
            "padded_per_valid": padded,
            "bound_flops_per_second": bound,
            "update_actor_pass_seconds": update_pass,
        }));
    }
    recurrent_products(&bounds, hidden as i64);
    out
}

/// The product every LSTM step runs one after the other, `[rows, H] × [H,
/// 4H]` (the state by the recurrent weights), alone on one thread, for the
/// row counts of the calls: its rate against the one-core bound of
/// `bounds`, the most any LSTM at these shapes can reach on its recurrent
/// part (80 % of the forward's products at the paper's widths). Printed.
fn recurrent_products(bounds: &Bounds, hidden: i64) {
    const REPETITIONS: usize = 400;
    tch::set_num_threads(1);
    println!();
    println!(
        "The recurrent product `[rows, {hidden}] × [{hidden}, {}]` alone, one thread, {REPETITIONS} in a row (best of 3), against the one-core bound:",
        4 * hidden
    );
    println!();
    println!("| rows | f32 share of bound | bf16 share of bound |");
    println!("| --- | --- | --- |");
    for rows in [16i64, 32, 64, 128, 256] {
        let share = |kind: Kind| {
            let h = Tensor::randn([rows, hidden], (Kind::Float, Device::Cpu)).to_kind(kind);
            let w = Tensor::randn([hidden, 4 * hidden], (Kind::Float, Device::Cpu)).to_kind(kind);
            let best = (0..3)
                .map(|_| {
                    let _ = h.matmul(&w);
                    let start = Instant::now();
                    for _ in 0..REPETITIONS {
                        let _ = h.matmul(&w);
                    }
                    start.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min);
            let rate = (REPETITIONS as i64 * 2 * rows * hidden * 4 * hidden) as f64 / best;
            let bound = bounds.get(kind, 1).unwrap_or(f64::NAN);
            100.0 * rate / bound
        };
        println!(
            "| {rows} | {:.0} % | {:.0} % |",
            share(Kind::Float),
            share(Kind::BFloat16)
        );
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
    let sequences = env_list("DIALNAV_BENCH_SEQUENCES", |name| {
        SequenceMethod::deserialize(name.into_deserializer())
            .map_err(|e: serde::de::value::Error| e.to_string())
    })
    .unwrap_or_else(|| vec![base.sequence]);
    let costs = env_list("DIALNAV_BENCH_CALL_COSTS", |cost| {
        cost.parse::<usize>().map_err(|e| format!("{cost:?}: {e}"))
    })
    .unwrap_or_default();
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
        let precision = dialnav_learner::train::ppo::precision_name(bf16);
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
    let mut keys: Vec<(Kind, i32)> = Vec::new();
    for v in &variants {
        let key = (kind_of(v), v.ppo.torch_threads);
        if !keys.contains(&key) {
            keys.push(key);
        }
    }
    let mut bounds = Bounds::default();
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
        for &(kind, cores) in &keys {
            bounds.measure(kind, cores);
        }
    }
    let bounds: Vec<f64> = variants
        .iter()
        .map(|v| bounds.get(kind_of(v), v.ppo.torch_threads).unwrap_or(0.0))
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
    let ceiling = lstm_ceiling(&plans, &sequences, &costs, &variants, &base);
    write_json_to("DIALNAV_BENCH_CEILING_JSON", &ceiling);
    write_json_to("DIALNAV_BENCH_JSON", &rows);
    write_json_to("DIALNAV_BENCH_SEGMENTS_JSON", &plans.lengths);
}
