#!/usr/bin/env python3
"""dialnav's GPU check: what the learner does on this machine's GPU, in one
run of at most about 8 minutes, every result in one JSON file and a summary.

    ./gpu-check [--out DIR] [--device cuda] [--budget-seconds 480]

Run by `gpu-check` (which points the binaries at this Python's torch). Each
step has its own time limit; a step that fails or runs out of time is
recorded with its log's tail and the rest go on:

  info         learner info: the device seen, the CUDA libraries, the precision
  equivalence  one PPO update (4,096 env steps, the paper's values, f32) on
               the CPU and on the device from the same seed, so the same
               initial weights and the same batch: losses, KL, gradient norm
               and every weight after the step compared
  speed        update seconds per 4,096 env steps on the device (f32, bf16)
               and on this CPU (f32, and bf16 where it has it): the median of
               updates 3-8 of a run of 8
  training     learner local --device DEV --preset fast within its limit, with
               its evaluation curve
  scaling      learner serve --device DEV (async, lag 1) with K actors of 32
               environments for K = 1, 2, 4, 8, 14 (those the cores allow),
               env steps/s over 20 s of each, beside the scaling model's
               prediction min(K r, B / T_u) (r: the one-actor rate, T_u: the
               device's f32 update from `speed`; docs/RESULTS.md "Scaling on
               paper")
"""

import argparse
import json
import os
import re
import shutil
import statistics
import struct
import subprocess
import sys
import time
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))
LEARNER = os.path.join(HERE, "bin", "learner")
ACTOR = os.path.join(HERE, "bin", "actor")
B = 4096
# When the whole check must be done (set by main): no command runs past it.
DEADLINE = float("inf")


def run(cmd, log, limit, **kw):
    """Runs cmd with a time limit, cut to what the check's budget has left;
    (exit code or 'timeout', seconds)."""
    limit = max(1.0, min(limit, DEADLINE - time.time() - 5))
    t0 = time.time()
    with open(log, "w") as f:
        try:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=limit, **kw).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    return rc, time.time() - t0


def tail(path, n=12):
    try:
        return open(path).read().splitlines()[-n:]
    except OSError:
        return []


def updates(run_dir):
    with open(os.path.join(run_dir, "updates.jsonl")) as f:
        return [json.loads(l) for l in f if l.strip()]


def safetensors(path):
    """name -> list of f32 (the format: u64 header length, JSON header, data)."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = struct.unpack(f"<{(b - a) // 4}f", data[a:b])
    return out


def config(out, name, text):
    path = os.path.join(out, name)
    with open(path, "w") as f:
        f.write(text)
    return path


def local(out, name, device, cfg, steps, limit):
    run_dir = os.path.join(out, name)
    rc, s = run([LEARNER, "local", "--config", cfg, "--device", device, "--seed", "1",
                 "--total-steps", str(steps), "--run-dir", run_dir, "--overwrite"],
                os.path.join(out, name + ".log"), limit)
    return run_dir, rc, s


def step_info(out, dev, results):
    rc, s = run([LEARNER, "info"], os.path.join(out, "info.log"), 60)
    text = open(os.path.join(out, "info.log")).read()
    line = lambda key: next((l.split(":", 1)[1].strip() for l in text.splitlines() if l.startswith(key + ":")), None)
    return {"ok": rc == 0, "seconds": s, "libtorch": line("libtorch"), "cuda": line("cuda"),
            "device_auto": line("device"), "bf16": line("bf16"), "cpu": line("cpu"), "text": text.splitlines()}


def step_equivalence(out, dev, results):
    cfg = config(out, "equivalence.toml", '[ppo]\nbf16 = false\n[train]\neval_interval = 1000000\neval_episodes = 1\n')
    runs = {}
    for device in ("cpu", dev):
        run_dir, rc, s = local(out, f"equivalence-{device.replace(':', '')}", device, cfg, B, 150)
        if rc != 0:
            return {"ok": False, "why": f"learner local --device {device}: exit {rc}", "log": tail(run_dir + ".log")}
        runs[device] = run_dir
    a, b = (updates(runs[d])[0] for d in ("cpu", dev))
    keys = ["policy_loss", "value_loss", "entropy", "approx_kl", "grad_norm", "clip_fraction"]
    rel = {k: abs(a[k] - b[k]) / max(abs(a[k]), 1e-12) for k in keys if k in a and k in b}
    wa, wb = (safetensors(os.path.join(runs[d], "last", "model.safetensors")) for d in ("cpu", dev))
    diff = max(max(abs(x - y) for x, y in zip(wa[n], wb[n])) for n in wa)
    tol = {"relative": 1e-3, "weights_abs": 1e-4}
    ok = all(v <= tol["relative"] for k, v in rel.items() if k != "clip_fraction") and diff <= tol["weights_abs"]
    return {"ok": ok, "cpu": {k: a.get(k) for k in keys}, dev: {k: b.get(k) for k in keys},
            "relative_difference": rel, "max_abs_weight_difference": diff, "tolerance": tol,
            "note": "clip_fraction is a count of samples past the clip edge: one sample's rounding moves it, so it is shown, not judged"}


def step_speed(out, dev, results):
    rows = []
    bf16_cpu = "bf16" in (results.get("info", {}).get("bf16") or "") and "computes the update in bf16" in (results.get("info", {}).get("bf16") or "")
    cases = [(dev, "off"), (dev, "on"), ("cpu", "off")] + ([("cpu", "on")] if bf16_cpu else [])
    cases = list(dict.fromkeys(cases))
    for device, bf16 in cases:
        flag = "true" if bf16 == "on" else "false"
        cfg = config(out, f"speed-{bf16}.toml", f'[ppo]\nbf16 = {flag}\n[train]\neval_interval = 1000000\neval_episodes = 1\n')
        name = f"speed-{device.replace(':', '')}-{bf16}"
        run_dir, rc, s = local(out, name, device, cfg, 8 * B, 150)
        row = {"device": device, "bf16": bf16, "exit": rc, "seconds": s}
        if rc == 0:
            u = [x["update_seconds"] for x in updates(run_dir)][2:8]
            row["update_seconds_per_4096"] = statistics.median(u)
            row["updates_timed"] = len(u)
        else:
            row["log"] = tail(run_dir + ".log")
        rows.append(row)
    return {"ok": all(r["exit"] == 0 for r in rows), "rows": rows}


def step_training(out, dev, results, limit):
    run_dir = os.path.join(out, "training")
    rc, s = run([LEARNER, "local", "--preset", "fast", "--device", dev, "--seed", "1", "--run-dir", run_dir,
                 "--overwrite"], run_dir + ".log", limit)
    curve = []
    try:
        with open(os.path.join(run_dir, "evals.jsonl")) as f:
            curve = [{k: e[k] for k in ("env_steps", "success_rate", "wall_seconds")} for e in map(json.loads, f)]
    except OSError:
        pass
    return {"ok": rc == 0 or (rc == "timeout" and curve != []), "exit": rc, "seconds": s, "limit": limit,
            "curve": curve, "note": "a run cut by its limit keeps the evaluations it reached"}


def metric(url, name):
    try:
        text = urllib.request.urlopen(url, timeout=5).read().decode()
    except OSError:
        return None
    m = re.search(rf"^{name} (\S+)$", text, re.M)
    return float(m.group(1)) if m else None


def step_scaling(out, dev, results, per_k):
    cores = os.cpu_count() or 2
    ks = [k for k in (1, 2, 4, 8, 14) if k <= max(1, cores - 2)] or [1]
    rows = []
    for k in ks:
        if time.time() + per_k + 15 > DEADLINE:
            rows.append({"actors": k, "ok": False, "why": "the check's budget ran out before this K"})
            continue
        name = f"scaling-{k}"
        serve_out = open(os.path.join(out, name + ".out"), "w")
        serve = subprocess.Popen([LEARNER, "serve", "--device", dev, "--mode", "async", "--max-policy-lag", "1",
                                  "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0", "--min-actors", str(k),
                                  "--total-steps", "1000000000", "--run-dir", os.path.join(out, name), "--overwrite"],
                                 stdout=serve_out, stderr=open(os.path.join(out, name + ".err"), "w"))
        actors = []
        try:
            addr = metrics = None
            for _ in range(300):
                text = open(os.path.join(out, name + ".out")).read()
                a = re.search(r"^listening on (\S+)$", text, re.M)
                m = re.search(r"^metrics on (\S+)$", text, re.M)
                if a and m:
                    addr, metrics = a.group(1), m.group(1)
                    break
                time.sleep(0.1)
            if not addr:
                rows.append({"actors": k, "ok": False, "why": "the learner did not listen", "log": tail(os.path.join(out, name + ".err"))})
                continue
            for i in range(k):
                actors.append(subprocess.Popen([ACTOR, "--connect", f"http://{addr}", "--envs", "32"],
                                               stdout=subprocess.DEVNULL, stderr=open(os.path.join(out, f"{name}-actor{i}.log"), "w")))
            time.sleep(5)
            s0, t0 = metric(metrics, "dialnav_learner_env_steps_total"), time.time()
            time.sleep(per_k)
            s1, t1 = metric(metrics, "dialnav_learner_env_steps_total"), time.time()
            ok = s0 is not None and s1 is not None and s1 > s0
            rows.append({"actors": k, "ok": ok, "env_steps_per_second": (s1 - s0) / (t1 - t0) if ok else None})
        finally:
            for p in actors + [serve]:
                p.terminate()
            for p in actors + [serve]:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
    speed = {(r["device"], r["bf16"]): r.get("update_seconds_per_4096") for r in results.get("speed", {}).get("rows", [])}
    t_u = {"f32": speed.get((dev, "off")), "bf16": speed.get((dev, "on"))}
    r1 = next((r["env_steps_per_second"] for r in rows if r["actors"] == 1 and r["ok"]), None)
    for r in rows:
        for p, t in t_u.items():
            r[f"predicted_{p}"] = min(r["actors"] * r1, B / t) if r1 and t else None
    return {"ok": all(r["ok"] for r in rows), "rows": rows, "T_u": t_u, "r_one_actor": r1,
            "model": "min(K r, B / T_u), B = 4096, T_u of the update in f32 and in bf16 (serve runs ppo.bf16 = auto); r taken as the one-actor rate (exact while one actor does not saturate the learner)"}


def summary(res):
    lines = [f"# dialnav GPU check ({res['device']})", "", f"- finished in {res['seconds']:.0f} s",
             f"- bundle: {res['bundle']}", ""]
    for name, r in res["steps"].items():
        lines.append(f"## {name}: {'ok' if r.get('ok') else 'FAILED'} ({r.get('step_seconds', 0):.0f} s)")
        if name == "info":
            lines += [f"- {k}: {r.get(k)}" for k in ("libtorch", "cuda", "device_auto", "bf16", "cpu")]
        elif name == "equivalence" and "relative_difference" in r:
            lines += [f"- {k}: relative difference {v:.2e}" for k, v in r["relative_difference"].items()]
            lines.append(f"- largest weight difference after the step: {r['max_abs_weight_difference']:.2e} (tolerance {r['tolerance']})")
        elif name == "speed":
            lines += ["| device | bf16 | update s / 4,096 env steps |", "| --- | --- | --- |"]
            lines += [f"| {x['device']} | {x['bf16']} | {x.get('update_seconds_per_4096', 'failed')} |" for x in r.get("rows", [])]
        elif name == "training":
            lines += [f"- exit {r.get('exit')} after {r.get('seconds', 0):.0f} s (limit {r.get('limit')} s)"]
            lines += [f"- {e['env_steps']:,} env steps: success {e['success_rate']:.2f} at {e['wall_seconds']:.0f} s" for e in r.get("curve", [])]
        elif name == "scaling":
            lines += ["| actors | env steps/s | predicted (f32 update) | predicted (bf16 update) |", "| --- | --- | --- | --- |"]
            fmt = lambda v: f"{v:,.0f}" if isinstance(v, (int, float)) else "—"
            lines += [f"| {x['actors']} | {fmt(x.get('env_steps_per_second'))} | {fmt(x.get('predicted_f32'))} | {fmt(x.get('predicted_bf16'))} |" for x in r.get("rows", [])]
        if not r.get("ok") and r.get("why"):
            lines.append(f"- why: {r['why']}")
        lines.append("")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="gpu-check-out")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--budget-seconds", type=float, default=480)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    global DEADLINE
    DEADLINE = t0 + args.budget_seconds
    res = {"device": args.device, "bundle": open(os.path.join(HERE, "VERSION")).read().strip() if os.path.exists(os.path.join(HERE, "VERSION")) else None, "steps": {}}
    left = lambda: args.budget_seconds - (time.time() - t0)
    plan = [("info", lambda r: step_info(args.out, args.device, r)),
            ("equivalence", lambda r: step_equivalence(args.out, args.device, r)),
            ("speed", lambda r: step_speed(args.out, args.device, r)),
            ("training", lambda r: step_training(args.out, args.device, r, max(30, min(200, left() - 150)))),
            ("scaling", lambda r: step_scaling(args.out, args.device, r, per_k=min(20, max(5, (left() - 30) / 6))))]
    done = {}
    for name, fn in plan:
        s0 = time.time()
        if left() < 20:
            r = {"ok": False, "why": "the check's budget ran out before this step"}
        else:
            try:
                r = fn(done)
            except Exception as e:  # a step's failure is recorded; the rest go on
                r = {"ok": False, "why": f"{type(e).__name__}: {e}"}
        r["step_seconds"] = time.time() - s0
        done[name] = r
        res["steps"][name] = r
        print(f"gpu-check: {name}: {'ok' if r.get('ok') else 'FAILED'} ({r['step_seconds']:.0f} s)", flush=True)
    res["seconds"] = time.time() - t0
    with open(os.path.join(args.out, "gpu-check.json"), "w") as f:
        json.dump(res, f, indent=2)
    text = summary(res)
    with open(os.path.join(args.out, "gpu-check.md"), "w") as f:
        f.write(text + "\n")
    print(text)
    return 0 if all(r.get("ok") for r in res["steps"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
