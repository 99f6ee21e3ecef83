"""What `actor env-pipe` costs a Python trainer: steps B environments
through `DialnavVecEnv` with uniformly random actions (no policy, no
training) and prints the wall time per batch step (docs/RESULTS.md).

    target/python-venv/bin/python scripts/bench_env_pipe.py [--actor PATH] [--envs B] [--batch-steps N]
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples" / "python"))
from dialnav_env_pipe import DialnavVecEnv  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--actor", default="target/release/actor", help="path of the actor binary")
    p.add_argument("--envs", type=int, default=32, help="environments (bench-sb3 uses 32)")
    p.add_argument("--batch-steps", type=int, default=3200, help="batch steps to time")
    a = p.parse_args()
    if a.envs < 1 or a.batch_steps < 1:
        p.error("--envs and --batch-steps must be positive")
    env = DialnavVecEnv(a.actor, num_envs=a.envs, seed=0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(a.batch_steps):
        env.step(rng.integers(0, env.action_space.n, size=a.envs))
    seconds = time.perf_counter() - t0
    env.close()
    print(
        f"{a.batch_steps} batch steps of {a.envs} environments ({a.batch_steps * a.envs} env steps) "
        f"in {seconds:.2f} s: {seconds / a.batch_steps * 1e6:.0f} µs per batch step"
    )


if __name__ == "__main__":
    main()
