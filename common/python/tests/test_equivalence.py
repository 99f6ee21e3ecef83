"""The package's episodes are dialnav's own: step for step the same as
`actor env-pipe`'s (the trainer's `EnvBatch` behind a pipe, read by
examples/python/dialnav_env_pipe.py), and rendered as `learner
transcript` prints them."""

import re
import subprocess
import sys

import numpy as np
from conftest import ROOT

import dialnav
from dialnav import RealEstateEnv, RealEstateVectorEnv

sys.path.insert(0, str(ROOT / "examples" / "python"))
from dialnav_env_pipe import DialnavVecEnv  # noqa: E402


def test_vector_env_is_env_pipe_step_for_step(actor):
    n, seed, steps = 16, 123, 2000
    pipe = DialnavVecEnv(str(actor), num_envs=n, seed=seed)
    envs = RealEstateVectorEnv(n)
    obs, _ = envs.reset(seed=seed)
    assert np.array_equal(obs, pipe.reset())
    rng = np.random.default_rng(1)
    episodes = 0
    for _ in range(steps):
        actions = rng.integers(0, envs.single_action_space.n, n)
        p_obs, p_rewards, p_dones, p_infos = pipe.step(actions)
        obs, rewards, terminated, truncated, infos = envs.step(actions)
        assert np.array_equal(obs, p_obs)
        assert np.array_equal(rewards, p_rewards)
        assert np.array_equal(terminated | truncated, p_dones)
        for i in np.flatnonzero(p_dones):
            episodes += 1
            assert truncated[i] == p_infos[i]["TimeLimit.truncated"]
            assert np.array_equal(infos["final_obs"][i], p_infos[i]["terminal_observation"])
            assert infos["final_info"]["is_success"][i] == p_infos[i]["is_success"]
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
