#!/usr/bin/env python3
"""Checks a `learner export` model against the checkpoint it came from.

    onnx_check.py MODEL.onnx [--trace MODEL.trace.jsonl] [--tolerance 1e-5]

`onnx.checker.check_model` (full check, shape inference) on the file; its
inputs and outputs named and shaped as the sidecar (MODEL.json) says; then
every decision of the trace (`learner export --trace-episodes N`) replayed
in ONNX Runtime on one thread, the recurrent state zeroed at each episode's
first decision and carried from h_out/c_out otherwise: the logits must lie
within the tolerance of the checkpoint's and the arg-max must be the output
the checkpoint took. Prints one JSON object (decisions, episodes, the
largest absolute logit difference); exits 1 on any failure.
"""

import argparse
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--trace", help="the trace (default: MODEL.trace.jsonl)")
    ap.add_argument("--tolerance", type=float, default=1e-5)
    args = ap.parse_args()
    stem = args.model[: -len(".onnx")]
    with open(stem + ".json") as f:
        sidecar = json.load(f)

    model = onnx.load(args.model)
    onnx.checker.check_model(model, full_check=True)
    shape = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    hidden, dim, outs = sidecar["hidden"], sidecar["input_dim"], sidecar["num_outputs"]
    want_in = [("obs", ["batch", dim]), ("h", ["batch", hidden]), ("c", ["batch", hidden])]
    want_out = [("logits", ["batch", outs]), ("h_out", ["batch", hidden]), ("c_out", ["batch", hidden])]
    got_in = [(v.name, shape(v)) for v in model.graph.input]
    got_out = [(v.name, shape(v)) for v in model.graph.output]
    failures = []
    if got_in != want_in or got_out != want_out:
        failures.append(f"graph signature {got_in} -> {got_out}, sidecar says {want_in} -> {want_out}")
    if len(sidecar["input"]) != dim or len(sidecar["outputs"]) != outs:
        failures.append("the sidecar's input or output table has another length than the model")

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(args.model, options, providers=["CPUExecutionProvider"])
    zeros = np.zeros((1, hidden), np.float32)
    h = c = zeros
    decisions, episodes, worst = 0, set(), 0.0
    with open(args.trace or stem + ".trace.jsonl") as f:
        for line in f:
            d = json.loads(line)
            if d["start"]:
                h = c = zeros
            obs = np.asarray(d["input"], np.float32)[None, :]
            logits, h, c = session.run(None, {"obs": obs, "h": h, "c": c})
            diff = float(np.max(np.abs(logits[0] - np.asarray(d["logits"], np.float32))))
            worst = max(worst, diff)
            if diff > args.tolerance:
                failures.append(f"episode {d['episode']}, decision {decisions}: logits differ by {diff:.3g}")
            if int(np.argmax(logits[0])) != d["output"]:
                failures.append(f"episode {d['episode']}, decision {decisions}: arg-max {int(np.argmax(logits[0]))}, the checkpoint took {d['output']}")
            decisions += 1
            episodes.add(d["episode"])
    if decisions == 0:
        failures.append("the trace holds no decision")
    print(json.dumps({
        "model": args.model,
        "method": sidecar["method"],
        "opset": model.opset_import[0].version,
        "decisions": decisions,
        "episodes": len(episodes),
        "max_abs_logit_diff": worst,
        "tolerance": args.tolerance,
        "failures": failures[:20],
    }))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
