"""Env steps per second of dialnav's simulator as Python sees it, for each
N of --envs: the package's native vector environment
(`RealEstateVectorEnv`, copy=False, actions drawn beforehand), the single
`RealEstateEnv` (N = 1 only), `actor env-pipe` through
examples/python/dialnav_env_pipe.py, and the Rust batch alone (`actor
bench`). Uniformly random joint actions, no policy. Run by
scripts/bench-python-env (on one core, pinned); writes DIR/bench-python-env.json
and .md.

    python scripts/bench_python_env.py --actor target/release/actor --out DIR [--envs 1,32,256] [--seconds S]
"""

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples" / "python"))
from dialnav_env_pipe import DialnavVecEnv  # noqa: E402

from dialnav import RealEstateEnv, RealEstateVectorEnv  # noqa: E402

A = 20  # the paper's domain: 12 informs, 3 guidance, 3 goto, stay, report


def timed(step, actions, seconds):
    """Steps through `actions` rows until `seconds` have passed (after a
    warm-up of 10 rows); batch steps and wall seconds."""
    for row in actions[:10]:
        step(row)
    k, t0 = 0, time.perf_counter()
    while True:
        for row in actions[k % (len(actions) - 10) + 10 :][:256]:
            step(row)
            k += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            return k, elapsed


def native(n, seconds, rng):
    envs = RealEstateVectorEnv(n, copy=False)
    envs.reset(seed=0)
    actions = rng.integers(0, A, (4096, n))
    k, s = timed(envs.step, actions, seconds)
    return k * n / s


def single(seconds, rng):
    env = RealEstateEnv()
    env.reset(seed=0)

    def step(row):
        _, _, terminated, truncated, _ = env.step(int(row[0]))
        if terminated or truncated:
            env.reset()

    k, s = timed(step, rng.integers(0, A, (4096, 1)), seconds)
    return k / s


def pipe(actor, n, seconds, rng):
    env = DialnavVecEnv(str(actor), num_envs=n, seed=0)
    k, s = timed(env.step, rng.integers(0, A, (4096, n)), seconds)
    env.close()
    return k * n / s


def rust(actor, n, seconds):
    steps = max(1000, int(20e6 * seconds / n))
    out = subprocess.run(
        [str(actor), "bench", "--envs", str(n), "--steps", str(steps)], check=True, capture_output=True, text=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])["env_steps_per_second"]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--actor", default="target/release/actor")
    p.add_argument("--out", required=True)
    p.add_argument("--envs", default="1,32,256")
    p.add_argument("--seconds", type=float, default=3.0, help="seconds per measurement")
    a = p.parse_args()
    sizes = [int(x) for x in a.envs.split(",")]
    if any(n < 1 for n in sizes) or a.seconds <= 0:
        p.error("--envs must be positive integers and --seconds positive")
    rng = np.random.default_rng(0)
    rows = []
    for n in sizes:
        row = {"envs": n, "native_vector": native(n, a.seconds, rng)}
        row["single_env"] = single(a.seconds, rng) if n == 1 else None
        row["env_pipe"] = pipe(a.actor, n, a.seconds, rng)
        row["rust_batch"] = rust(a.actor, n, a.seconds)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"python": platform.python_version(), "seconds_each": a.seconds, "rows": rows}
    (out / "bench-python-env.json").write_text(json.dumps(report, indent=2) + "\n")

    def m(x):
        return "—" if x is None else f"{x / 1e6:.2f} M"

    lines = [
        "| N | native vector env (Python) | single env (Python) | env-pipe (Python) | Rust batch (`actor bench`) | native ÷ Rust |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['envs']} | {m(r['native_vector'])} | {m(r['single_env'])} | {m(r['env_pipe'])} | "
            f"{m(r['rust_batch'])} | {r['native_vector'] / r['rust_batch']:.2f} |"
        )
    (out / "bench-python-env.md").write_text("env steps per second, one core\n\n" + "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
