"""The package's episodes are dialnav's own: step for step the same as
`actor env-pipe` (the trainer's `EnvBatch` behind a pipe), and rendered
as `learner transcript` prints them."""

import json
import re
import subprocess

import numpy as np

import dialnav
from dialnav import RealEstateEnv, RealEstateVectorEnv

FLAG_TERMINATED, FLAG_TRUNCATED, FLAG_SUCCESS = 1, 2, 4


class Pipe:
    """`actor env-pipe`, spoken as examples/python/dialnav_env_pipe.py does."""

    def __init__(self, actor, n, seed):
        self.proc = subprocess.Popen(
            [str(actor), "env-pipe", "--envs", str(n), "--seed", str(seed)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        header = json.loads(self.proc.stdout.readline())
        self.n, self.d = header["num_envs"], header["obs_dim"]
        self.obs = self._floats(self.n * self.d).reshape(self.n, self.d)

    def _floats(self, k):
        data = self.proc.stdout.read(4 * k)
        assert len(data) == 4 * k, "env-pipe ended"
        return np.frombuffer(data, dtype="<f4").copy()

    def step(self, actions):
        self.proc.stdin.write(np.asarray(actions, dtype="<u4").tobytes())
        self.proc.stdin.flush()
        obs = self._floats(self.n * self.d).reshape(self.n, self.d)
        rewards = self._floats(self.n)
        flags = np.frombuffer(self.proc.stdout.read(self.n), dtype=np.uint8)
        final = self._floats(self.n * self.d).reshape(self.n, self.d)
        return obs, rewards, flags, final

    def close(self):
        self.proc.stdin.close()
        assert self.proc.wait(timeout=10) == 0


def test_vector_env_is_env_pipe_step_for_step(actor):
    n, seed, steps = 16, 123, 2000
    pipe = Pipe(actor, n, seed)
    envs = RealEstateVectorEnv(n)
    obs, _ = envs.reset(seed=seed)
    assert np.array_equal(obs, pipe.obs)
    rng = np.random.default_rng(1)
    episodes = 0
    for _ in range(steps):
        actions = rng.integers(0, envs.single_action_space.n, n)
        p_obs, p_rewards, flags, p_final = pipe.step(actions)
        obs, rewards, terminated, truncated, infos = envs.step(actions)
        assert np.array_equal(obs, p_obs)
        assert np.array_equal(rewards, p_rewards)
        assert np.array_equal(terminated, (flags & FLAG_TERMINATED) != 0)
        assert np.array_equal(truncated, (flags & FLAG_TRUNCATED) != 0)
        for i in np.flatnonzero(terminated | truncated):
            episodes += 1
            assert np.array_equal(infos["final_obs"][i], p_final[i])
            assert infos["final_info"]["is_success"][i] == bool(flags[i] & FLAG_SUCCESS)
    pipe.close()
    assert episodes > 1000


def act_key(act):
    """A transcript act `intent-domain-slot-value` as the key of
    `description["actions"]`."""
    intent, domain, slot, _ = act.split("-", 3)
    return f"inform-{domain}-{slot}" if intent == "inform" else f"{intent}-{domain}"


def test_render_is_learner_transcript(learner):
    for episode in (0, 4, 17):
        text = subprocess.run(
            [str(learner), "transcript", "--policy", "rd-sr", "--seed", str(episode)],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.splitlines()
        env = RealEstateEnv(render_mode="ansi")
        env.reset(options={"episode_seed": dialnav.evaluation_episode_seed(0, episode)})
        start = env.render().splitlines()
        assert start[1:] == text[1:3], "the task and the start"
        names = env.description["actions"]
        steps = [text[i : i + 3] for i in range(3, len(text) - 1, 3)]
        for k, lines in enumerate(steps):
            act = re.search(r"Robot: \[([^\]]+)\]", lines[0]).group(1)
            _, _, terminated, truncated, _ = env.step(names.index(act_key(act)))
            rendered = env.render().splitlines()
            assert rendered[:3] == lines, f"episode {episode}, step {k + 1}"
        assert terminated or truncated
        assert rendered[3] == text[-1], "the outcome"
