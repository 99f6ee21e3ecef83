//! One action of a checkpoint's policy in process (tch, batch 1): the
//! seconds of each `ActorCritic::act_step` call over the decisions of a
//! trace (`learner export --trace-episodes`), the state zeroed where an
//! episode starts and carried otherwise, repeated to `DIALNAV_BENCH_CALLS`
//! calls (default 20,000) after 1,000 of warm-up, on `DIALNAV_BENCH_THREADS`
//! torch threads (default 1). Prints one JSON object: calls, median and
//! 99th-percentile microseconds, and whether every arg-max matched the
//! trace. `scripts/bench-policy-latency` runs it beside ONNX Runtime and the
//! policy server.
//!
//! `DIALNAV_CHECKPOINT=DIR DIALNAV_TRACE=FILE cargo bench --workspace --profile release --bench act_latency`

mod support;

use std::time::Instant;

use dialnav_learner::run::learned::load_policy;
use tch::Tensor;

fn main() {
    support::set_torch_threads();
    let var = |name: &str| {
        std::env::var(name).unwrap_or_else(|_| panic!("set {name} (see the bench's doc)"))
    };
    let (_, _, model) = load_policy(std::path::Path::new(&var("DIALNAV_CHECKPOINT")))
        .expect("DIALNAV_CHECKPOINT is a checkpoint");
    let calls: usize = std::env::var("DIALNAV_BENCH_CALLS")
        .ok()
        .and_then(|c| c.parse().ok())
        .unwrap_or(20_000);
    let trace: Vec<(bool, Vec<f32>, i64)> = std::fs::read_to_string(var("DIALNAV_TRACE"))
        .expect("DIALNAV_TRACE is readable")
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a trace line");
            let input = v["input"]
                .as_array()
                .expect("input")
                .iter()
                .map(|x| x.as_f64().expect("a float") as f32)
                .collect();
            (
                v["start"].as_bool().expect("start"),
                input,
                v["output"].as_i64().expect("output"),
            )
        })
        .collect();
    assert!(!trace.is_empty(), "the trace holds no decision");
    let dim = model.input_dim() as i64;
    let mut state = model.zero_state(1);
    let mut seconds = Vec::with_capacity(calls);
    let mut matched = true;
    for k in 0..calls + 1000 {
        let (start, input, output) = &trace[k % trace.len()];
        let t0 = Instant::now();
        let obs = Tensor::from_slice(input).view([1, dim]);
        let starts = Tensor::from_slice(&[f32::from(u8::from(*start))]);
        let (logits, next) = model.act_step(&obs, &starts, &state);
        let action = logits.argmax(-1, false).int64_value(&[0]);
        let dt = t0.elapsed().as_secs_f64();
        state = next;
        matched &= action == *output;
        if k >= 1000 {
            seconds.push(dt);
        }
    }
    seconds.sort_by(f64::total_cmp);
    let q = |p: f64| seconds[((seconds.len() - 1) as f64 * p).round() as usize] * 1e6;
    println!(
        "{}",
        serde_json::json!({
            "calls": calls,
            "median_us": q(0.5),
            "p99_us": q(0.99),
            "actions_match_trace": matched,
            "torch_threads": tch::get_num_threads(),
        })
    );
}
