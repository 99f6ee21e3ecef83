//! Recurrent state across chunks: a sequence collected as two chunks trains
//! to the same outputs and gradients as the same sequence in one chunk, cut
//! where the chunks meet (training never propagates gradients across a chunk
//! boundary: the second chunk starts from its stored state). And the LSTM
//! run in time chunks (`SequenceMethod::Chunked`) in bf16 errs against f32
//! no more than in buckets.

use std::sync::Arc;

use dialnav_common::agent::policy::{ActorCritic, PolicyConfig, RecurrentState};
use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker, TrajectoryChunk};
use dialnav_common::agent::sequence::{Cell, SegmentPlan, SequenceMethod, plan_chunks, run_cell};
use dialnav_common::env::input::InputKind;
use dialnav_common::env::sim::Sim;
use tch::{Device, Kind, Tensor};

fn config() -> PolicyConfig {
    PolicyConfig {
        hidden: 16,
        mlp_hidden: 8,
        ..PolicyConfig::default()
    }
}

/// A loss summed over steps `from..to` of a `[T, B]` output.
fn loss_over(values: &Tensor, logits: &Tensor, from: i64, to: i64) -> Tensor {
    let v = values.narrow(0, from, to - from);
    let l = logits.narrow(0, from, to - from);
    v.sum(Kind::Float)
        + l.log_softmax(-1, Kind::Float)
            .select(-1, 3)
            .sum(Kind::Float)
}

fn obs(chunk: &TrajectoryChunk) -> Tensor {
    let (t, b, d) = (
        chunk.n_steps as i64,
        chunk.num_envs as i64,
        chunk.obs_dim as i64,
    );
    Tensor::from_slice(&chunk.obs).view([t, b, d])
}

fn grads(model: &ActorCritic, f: impl Fn() -> Tensor) -> Vec<Tensor> {
    let vars = model.var_store().trainable_variables();
    for v in &vars {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
    f().backward();
    vars.iter().map(|v| v.grad().copy()).collect()
}

fn same(a: &[Tensor], b: &[Tensor], what: &str) {
    for (x, y) in a.iter().zip(b) {
        assert!(x.allclose(y, 1e-4, 1e-5, false), "{what}: gradients differ");
    }
}

#[test]
fn a_sequence_split_across_two_chunks_trains_as_one() {
    let sim = Arc::new(Sim::paper());
    let model = ActorCritic::new_seeded(&config(), 79, 20, Device::Cpu, 4);
    let weights = model.to_flat();
    let worker = |n_steps| {
        let mut w = RolloutWorker::new(sim.clone(), InputKind::Joint, &config(), 3, n_steps, 21);
        w.set_weights(PolicyVersion(0), &weights).unwrap();
        w
    };
    // One chunk of 40 steps, and the same 40 steps as two chunks of 20.
    let whole = worker(40).collect();
    let mut halves = worker(20);
    let (first, second) = (halves.collect(), halves.collect());
    assert_eq!(whole.actions[..60], first.actions[..]);
    assert_eq!(whole.actions[60..], second.actions[..]);
    assert!(
        second.initial_state[0].iter().any(|x| *x != 0.0),
        "the second chunk starts mid-episode"
    );
    let run = |c: &TrajectoryChunk, method| {
        let state = RecurrentState::from_vecs(&c.initial_state, 3, 16);
        model
            .forward_with(&obs(c), &c.episode_starts, &state, method)
            .0
    };
    for method in [
        SequenceMethod::StepLoop,
        SequenceMethod::Packed,
        SequenceMethod::Bucketed,
        SequenceMethod::Chunked,
    ] {
        let (w, a, b) = (
            run(&whole, method),
            run(&first, method),
            run(&second, method),
        );
        // The same outputs, step for step.
        assert!(
            w.values
                .narrow(0, 0, 20)
                .allclose(&a.values, 1e-5, 1e-6, false),
            "{method:?}"
        );
        assert!(
            w.values
                .narrow(0, 20, 20)
                .allclose(&b.values, 1e-5, 1e-6, false),
            "{method:?}"
        );
        assert!(
            w.logits
                .narrow(0, 20, 20)
                .allclose(&b.logits, 1e-5, 1e-6, false),
            "{method:?}"
        );
        // The first half trains alike.
        let g_whole = grads(&model, || {
            let w = run(&whole, method);
            loss_over(&w.values, &w.logits, 0, 20)
        });
        let g_first = grads(&model, || {
            let a = run(&first, method);
            loss_over(&a.values, &a.logits, 0, 20)
        });
        same(&g_whole, &g_first, "first half");
        // The second half trains from the stored state as from the state the
        // whole sequence reached there.
        let g_cut = grads(&model, || {
            let zero = model.zero_state(3);
            let starts = &whole.episode_starts;
            let (_, mid) = model.forward_with(
                &obs(&whole).narrow(0, 0, 20),
                &starts[..60],
                &zero,
                SequenceMethod::StepLoop,
            );
            let mid = mid.unwrap();
            let cut = |s: &tch::nn::LSTMState| tch::nn::LSTMState((s.0.0.detach(), s.0.1.detach()));
            let mid = RecurrentState {
                actor: cut(&mid.actor),
                critic: cut(&mid.critic),
            };
            let (out, _) =
                model.forward_with(&obs(&whole).narrow(0, 20, 20), &starts[60..], &mid, method);
            loss_over(&out.values, &out.logits, 0, 20)
        });
        let g_second = grads(&model, || {
            let b = run(&second, method);
            loss_over(&b.values, &b.logits, 0, 20)
        });
        same(&g_cut, &g_second, "second half");
    }
}

/// In bf16 the chunks carry the state between calls as bf16 outputs,
/// where a bucket carries it inside one call: their error against the
/// f32 run is no larger than the buckets' (2026-12-20: about 0.3 % in the
/// outputs and 0.3–0.4 % in the hidden weights' gradient for both; the
/// draws vary with the other tests sharing torch's generator).
/// `--nocapture` prints the errors.
#[test]
fn chunks_in_bf16_err_no_more_than_buckets() {
    tch::manual_seed(9);
    let (t, b, input, hidden) = (64usize, 24usize, 16i64, 64i64);
    let starts: Vec<bool> = (0..t * b)
        .map(|i| i < b || (i * 2_654_435_761) % 13 == 0)
        .collect();
    let plan = SegmentPlan::new(&starts, t, b);
    assert!(
        plan_chunks(&plan.batch_sizes, t).len() >= 2,
        "several chunks"
    );
    let z = Tensor::randn([t as i64, b as i64, input], (Kind::Float, Device::Cpu));
    let h0 = Tensor::randn([1, b as i64, hidden], (Kind::Float, Device::Cpu)) * 0.5;
    let c0 = Tensor::randn([1, b as i64, hidden], (Kind::Float, Device::Cpu));
    let k = 1.0 / (hidden as f64).sqrt();
    let uniform = |shape: &[i64]| (Tensor::rand(shape, (Kind::Float, Device::Cpu)) * 2.0 - 1.0) * k;
    let p = [
        uniform(&[4 * hidden, input]),
        uniform(&[4 * hidden, hidden]),
        uniform(&[4 * hidden]),
        uniform(&[4 * hidden]),
    ];
    let run = |method, kind: Kind| {
        let leaf: Vec<Tensor> = p
            .iter()
            .map(|x| x.detach().set_requires_grad(true))
            .collect();
        let lp = [
            leaf[0].to_kind(kind),
            leaf[1].to_kind(kind),
            leaf[2].to_kind(kind),
            leaf[3].to_kind(kind),
        ];
        let (h, c) = (h0.to_kind(kind), c0.to_kind(kind));
        let (out, _) = run_cell(Cell::Lstm, method, &lp, &z.to_kind(kind), &starts, &h, &c);
        let out = out.to_kind(Kind::Float);
        (&out * &out).sum(Kind::Float).backward();
        (out.detach(), leaf[1].grad())
    };
    let relative = |a: &Tensor, b: &Tensor| {
        f64::try_from((a - b).norm()).unwrap() / f64::try_from(b.norm()).unwrap()
    };
    let (out, grad) = run(SequenceMethod::StepLoop, Kind::Float);
    let errors = |method| {
        let (o, g) = run(method, Kind::BFloat16);
        (relative(&o, &out), relative(&g, &grad))
    };
    let (bucket_out, bucket_grad) = errors(SequenceMethod::Bucketed);
    let (chunk_out, chunk_grad) = errors(SequenceMethod::Chunked);
    eprintln!(
        "bf16 against f32: buckets outputs {bucket_out:.4}, hidden-weight gradient {bucket_grad:.4}; chunks {chunk_out:.4}, {chunk_grad:.4}"
    );
    assert!(bucket_out < 0.05 && bucket_grad < 0.05, "bf16 near f32");
    assert!(chunk_out <= 1.5 * bucket_out + 1e-3, "outputs");
    assert!(chunk_grad <= 1.5 * bucket_grad + 1e-3, "gradients");
}
