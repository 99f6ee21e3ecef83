"""sb3-contrib's RecurrentPPO at the paper's values on dialnav's environments.

Trains `MlpLstmPolicy` (separate actor and critic LSTMs of 256, 64-64 tanh
heads) through `dialnav.sb3.Sb3VecEnv` (the `dialnav` package's native
vector environment) for --total-steps env steps on --threads torch threads
and prints one JSON object: env steps, wall seconds, env steps per second,
episodes and the success rate of the episodes of the last 100,000 steps.
Run by scripts/bench-sb3 in target/python-venv (scripts/python-venv).
"""

import argparse
import json
import time

start = time.monotonic()
import torch  # noqa: E402
from sb3_contrib import RecurrentPPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from dialnav.sb3 import Sb3VecEnv  # noqa: E402


class Episodes(BaseCallback):
    """Counts ended episodes and their successes, with the step each ended at."""

    def __init__(self):
        super().__init__()
        self.ended = []

    def _on_step(self):
        for info in self.locals["infos"]:
            if "is_success" in info:
                self.ended.append((self.num_timesteps, info["is_success"]))
        return True


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--total-steps", type=int, default=2_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    env = Sb3VecEnv(num_envs=32, seed=args.seed)
    # The paper's values (section VI-B), as `--preset paper` has them.
    model = RecurrentPPO(
        "MlpLstmPolicy",
        env,
        learning_rate=0.002,
        n_steps=128,
        batch_size=4096,
        n_epochs=10,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.1,
        vf_coef=0.5,
        ent_coef=0.0,
        max_grad_norm=0.5,
        policy_kwargs=dict(
            lstm_hidden_size=256,
            net_arch=dict(pi=[64, 64], vf=[64, 64]),
            activation_fn=torch.nn.Tanh,
            shared_lstm=False,
            enable_critic_lstm=True,
            optimizer_kwargs=dict(eps=1e-5),
        ),
        seed=args.seed,
        device="cpu",
    )
    episodes = Episodes()
    model.learn(total_timesteps=args.total_steps, callback=episodes)
    env.close()
    wall = time.monotonic() - start
    steps = model.num_timesteps
    late = [s for t, s in episodes.ended if t > steps - 100_000]
    print(json.dumps({
        "trainer": "sb3-contrib RecurrentPPO",
        "env_steps": steps,
        "wall_seconds": wall,
        "env_steps_per_second": steps / wall,
        "episodes": len(episodes.ended),
        "rollout_success_rate_last_100k": sum(late) / max(len(late), 1),
        "torch_threads": args.threads,
        "torch": torch.__version__,
    }))


if __name__ == "__main__":
    main()
