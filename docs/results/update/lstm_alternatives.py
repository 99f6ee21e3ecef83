# What else the venv's torch (2.15, CPU, one thread) offers for the update's bf16 LSTM,
# measured on the calls the update makes: the least-cost buckets of the bench's rollouts
# (plan_buckets of common/src/agent/sequence.rs, replicated in bucket_padding.py),
# forward and backward with the input's gradient, input 64, hidden 256 (the paper's).
#
#   oneDNN bf16        torch.nn.LSTM in bf16: what Tensor::lstm runs in the update
#   oneDNN f32         the same in f32, for comparison
#   ATen bf16          torch.backends.mkldnn disabled: ATen's own LSTM (products + cell ops)
#   step loop bf16     one input product, then per step a bf16 product and the gates in f32
#                      (what an LSTM written with tch's ops would run), autograd backward
#   f32, bf16 math     the f32 oneDNN LSTM told to compute its products in bf16
#                      (torch.backends.mkldnn.rnn.fp32_precision = "bf16")
#   oneDNN bf16 <=64   the bf16 kernel with each call split into calls of at most 64 rows
#   (and <=32)
#
# Rates are on the valid row-steps, against the best 2048^3 product of the same precision
# measured here between rounds (bf16's for the f32 LSTM with bf16 math). Variants alternate,
# five rounds; best and mean printed.
#
# Segment lengths: DIALNAV_BENCH_SEGMENTS_JSON=$PWD/docs/results/update/bench_segment_lengths.json
#   cargo bench -p dialnav-learner --bench update_phases
# Last, what a new shape costs oneDNN the first time.
# Run (idle machine): .venv/bin/python docs/results/update/lstm_alternatives.py
import json, os, sys, time
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bucket_padding import LENGTHS, plan, up  # noqa: E402 (plan_buckets' replica)

ROLLOUTS, ROUNDS, H, I = 4, 5, 256, 64
CALL_COST = 200  # BUCKET_CALL_COST
torch.set_num_threads(1)
torch.manual_seed(0)


def split(calls, rmax):
    out = []
    for l, r in calls:
        piece = up(-(-r // -(-r // rmax)), 8)
        while r > 0:
            out.append((l, min(piece, r)))
            r -= piece
    return out


def step_loop(x, lstm):
    w_ih, w_hh = lstm.weight_ih_l0, lstm.weight_hh_l0
    b = lstm.bias_ih_l0 + lstm.bias_hh_l0
    steps, rows, _ = x.shape
    xw = torch.addmm(b, x.reshape(steps * rows, I), w_ih.t()).reshape(steps, rows, 4 * H)
    h = x.new_zeros(rows, H)
    c = torch.zeros(rows, H)
    outs = []
    for t in range(steps):
        i, f, g, o = torch.addmm(xw[t], h, w_hh.t()).float().chunk(4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = (torch.sigmoid(o) * torch.tanh(c)).to(x.dtype)
        outs.append(h)
    return torch.stack(outs)


def bound(dtype):
    a, b = torch.randn(2048, 2048, dtype=dtype), torch.randn(2048, 2048, dtype=dtype)
    a @ b
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * 2048**3 / best


lengths = json.load(open(LENGTHS))
plans = [plan(l, CALL_COST) for l in lengths]
valid_all = sum(sum(l) for l in lengths)
print(f"replica of plan_buckets over the {len(lengths)} rollouts: "
      f"{sum(map(len, plans)) / len(plans):.1f} calls, "
      f"padded / valid {sum(l * r for p in plans for l, r in p) / valid_all:.3f}")
plans, valid = plans[:ROLLOUTS], sum(sum(l) for l in lengths[:ROLLOUTS])
flops = 3 * 2 * 4 * H * (I + H) * valid

# name: (dtype, calls per rollout, LSTM kind, mkldnn enabled, rnn fp32_precision)
variants = {
    "oneDNN bf16": (torch.bfloat16, plans, "lstm", True, "none"),
    "oneDNN f32": (torch.float32, plans, "lstm", True, "none"),
    "ATen bf16 (oneDNN off)": (torch.bfloat16, plans, "lstm", False, "none"),
    "step loop bf16": (torch.bfloat16, plans, "loop", True, "none"),
    "f32, bf16 math": (torch.float32, plans, "lstm", True, "bf16"),
    "oneDNN bf16, <=64 rows": (torch.bfloat16, [split(p, 64) for p in plans], "lstm", True, "none"),
    "oneDNN bf16, <=32 rows": (torch.bfloat16, [split(p, 32) for p in plans], "lstm", True, "none"),
}
lstms = {dt: torch.nn.LSTM(I, H).to(dt) for dt in (torch.float32, torch.bfloat16)}


def run(dtype, passes, kind, mkldnn, precision):
    torch.backends.mkldnn.enabled = mkldnn
    torch.backends.mkldnn.rnn.fp32_precision = precision
    lstm = lstms[dtype]
    start = time.perf_counter()
    for calls in passes:
        for l, r in calls:
            x = torch.randn(l, r, I, dtype=dtype, requires_grad=True)
            out = lstm(x)[0] if kind == "lstm" else step_loop(x, lstm)
            out.backward(torch.ones_like(out))
    seconds = time.perf_counter() - start
    torch.backends.mkldnn.enabled = True
    torch.backends.mkldnn.rnn.fp32_precision = "none"
    return seconds


seconds = {name: [] for name in variants}
bounds = {torch.float32: 0.0, torch.bfloat16: 0.0}
for v in variants.values():
    run(*v)  # warm-up: every shape seen once
for round_ in range(ROUNDS):
    for name, v in variants.items():
        seconds[name].append(run(*v))
        print(f"  round {round_}: {name}: {seconds[name][-1] / ROLLOUTS:.4f} s per pass", file=sys.stderr)
    for dt in bounds:
        bounds[dt] = max(bounds[dt], bound(dt))

print(f"bound, one thread: f32 {bounds[torch.float32] / 1e9:.1f}, bf16 {bounds[torch.bfloat16] / 1e9:.1f} GFLOP/s; "
      f"{flops / ROLLOUTS / 1e9:.2f} GFLOP per pass, {ROLLOUTS} rollouts")
print()
print("| LSTM | calls per pass | s per pass, best | mean | GFLOP/s (best) | share of its precision's bound |")
print("| --- | --- | --- | --- | --- | --- |")
for name, (dtype, passes, _kind, _mkldnn, precision) in variants.items():
    if precision == "bf16":
        dtype = torch.bfloat16
    best, mean = min(seconds[name]), sum(seconds[name]) / ROUNDS
    rate = flops / best
    print(f"| {name} | {sum(map(len, passes)) / ROLLOUTS:.1f} | {best / ROLLOUTS:.4f} | {mean / ROLLOUTS:.4f} | "
          f"{rate / 1e9:.1f} | {100 * rate / bounds[dtype]:.0f} % |")

# What a shape oneDNN has not seen costs: the first call (forward and backward) of each
# of 12 new shapes against the best of the next two.
print()
print("| precision | a new shape's first call, extra ms (12 shapes) | median | a call, ms (median) |")
print("| --- | --- | --- | --- |")
for dtype, name in ((torch.float32, "f32"), (torch.bfloat16, "bf16")):
    extra, calls = [], []
    for k in range(12):
        x = torch.randn(17 + k, 33 + 3 * k, I, dtype=dtype, requires_grad=True)
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            out = lstms[dtype](x)[0]
            out.backward(torch.ones_like(out))
            times.append(time.perf_counter() - t0)
        extra.append(1e3 * (times[0] - min(times[1:])))
        calls.append(1e3 * min(times[1:]))
    median = lambda v: sorted(v)[len(v) // 2]
    print(f"| {name} | {' / '.join(f'{e:.1f}' for e in extra)} | {median(extra):.1f} | {median(calls):.1f} |")
