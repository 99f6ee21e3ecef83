#!/usr/bin/env python3
"""One action's latency, batch 1, measured from Python (scripts/bench-policy-latency).

    bench_policy_latency.py ort MODEL.onnx CALLS
        ONNX Runtime on one thread: each session.run over the trace's
        decisions (MODEL.trace.jsonl; the state zeroed at each episode's
        start, carried otherwise), after 1,000 calls of warm-up
    bench_policy_latency.py server HOST:PORT CALLS
        learner serve-policy's round trip: each Act of sessions played to
        their end (the robot in the entrance, the user with it, no answer)

Prints one JSON object: calls, median and 99th-percentile microseconds.
"""

import json
import os
import sys
import time

import numpy as np


def quantiles(seconds):
    s = np.sort(np.asarray(seconds))
    q = lambda p: float(s[int(round((len(s) - 1) * p))] * 1e6)
    return {"calls": len(s), "median_us": q(0.5), "p99_us": q(0.99)}


def bench_ort(model, calls):
    import onnxruntime as ort
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    trace = [json.loads(l) for l in open(model[: -len(".onnx")] + ".trace.jsonl")]
    hidden = json.load(open(model[: -len(".onnx")] + ".json"))["hidden"]
    zeros = np.zeros((1, hidden), np.float32)
    inputs = [(d["start"], np.asarray(d["input"], np.float32)[None, :], d["output"]) for d in trace]
    h = c = zeros
    seconds, matched = [], True
    for k in range(calls + 1000):
        start, obs, output = inputs[k % len(inputs)]
        t0 = time.perf_counter()
        if start:
            h = c = zeros
        logits, h, c = session.run(None, {"obs": obs, "h": h, "c": c})
        action = int(np.argmax(logits[0]))
        dt = time.perf_counter() - t0
        matched &= action == output
        if k >= 1000:
            seconds.append(dt)
    return {**quantiles(seconds), "actions_match_trace": bool(matched), "onnxruntime": ort.__version__}


def bench_server(address, calls):
    import grpc
    sys.path.insert(0, os.environ["DIALNAV_POLICY_STUBS"])
    from dialnav.v1 import policy_pb2 as pb, policy_pb2_grpc as rpc
    with grpc.insecure_channel(address) as channel:
        policy = rpc.PolicyStub(channel)
        info = policy.Describe(pb.DescribeRequest())
        seconds, session = [], None
        perception = pb.Perception(robot_room=info.entrance, user_present=True, feedback=pb.FEEDBACK_NONE)
        for k in range(calls + 1000):
            if session is None:
                session = policy.OpenSession(pb.OpenSessionRequest(house=info.houses[0])).session_id
            t0 = time.perf_counter()
            reply = policy.Act(pb.ActRequest(session_id=session, perception=perception))
            dt = time.perf_counter() - t0
            if reply.session_over:
                policy.CloseSession(pb.CloseSessionRequest(session_id=session))
                session = None
            if k >= 1000:
                seconds.append(dt)
    return quantiles(seconds)


if __name__ == "__main__":
    kind, target, calls = sys.argv[1], sys.argv[2], int(sys.argv[3])
    print(json.dumps(bench_ort(target, calls) if kind == "ort" else bench_server(target, calls)))
