"""dialnav's training environments as a Stable-Baselines3 VecEnv.

`DialnavVecEnv` runs `actor env-pipe --envs N --seed S` and speaks its
binary protocol (actor/src/env_pipe.rs): the simulator, the dialog state
tracker and the policy input are dialnav's own, so an sb3 / sb3-contrib
algorithm trains on exactly the environment `learner local` trains on.
An ended episode's environment is reset by the pipe itself; its last
observation is in `infos[i]["terminal_observation"]`, a step-limit end is
flagged `infos[i]["TimeLimit.truncated"]` (sb3 bootstraps from it), and
`infos[i]["is_success"]` says whether the episode succeeded.

    from dialnav_env_pipe import DialnavVecEnv
    env = DialnavVecEnv("target/release/actor", num_envs=32, seed=0)
"""

import json
import subprocess

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

PROTOCOL = "dialnav-env-pipe/1"
FLAG_TERMINATED, FLAG_TRUNCATED, FLAG_SUCCESS = 1, 2, 4


class DialnavVecEnv(VecEnv):
    """B dialnav training environments behind one `actor env-pipe`."""

    def __init__(self, actor_binary, num_envs=32, seed=0):
        self._proc = subprocess.Popen(
            [actor_binary, "env-pipe", "--envs", str(num_envs), "--seed", str(seed)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        header = json.loads(self._proc.stdout.readline())
        if header.get("protocol") != PROTOCOL:
            raise RuntimeError(f"actor env-pipe speaks {header.get('protocol')!r}, not {PROTOCOL}")
        self._b, self._d = header["num_envs"], header["obs_dim"]
        self.max_steps = header["max_steps"]
        self._obs = self._floats(self._b * self._d).reshape(self._b, self._d)
        self._actions = None
        self.render_mode = None
        obs_space = gym.spaces.Box(-np.inf, np.inf, shape=(self._d,), dtype=np.float32)
        super().__init__(self._b, obs_space, gym.spaces.Discrete(header["num_actions"]))

    def _read(self, n):
        data = self._proc.stdout.read(n)
        if len(data) != n:
            raise RuntimeError(f"actor env-pipe ended (exit status {self._proc.poll()})")
        return data

    def _floats(self, n):
        return np.frombuffer(self._read(4 * n), dtype="<f4").copy()

    def reset(self):
        # The pipe's environments start their episodes themselves (each
        # ended episode is followed by the next of its seed sequence); the
        # first observations were read at start-up.
        return self._obs

    def step_async(self, actions):
        self._actions = np.asarray(actions, dtype="<u4").reshape(self._b)

    def step_wait(self):
        self._proc.stdin.write(self._actions.tobytes())
        self._proc.stdin.flush()
        b, d = self._b, self._d
        obs = self._floats(b * d).reshape(b, d)
        rewards = self._floats(b)
        flags = np.frombuffer(self._read(b), dtype=np.uint8)
        final = self._floats(b * d).reshape(b, d)
        dones = (flags & (FLAG_TERMINATED | FLAG_TRUNCATED)) != 0
        infos = [{} for _ in range(b)]
        for i in np.flatnonzero(dones):
            infos[i] = {
                "terminal_observation": final[i],
                "TimeLimit.truncated": bool(flags[i] & FLAG_TRUNCATED and not flags[i] & FLAG_TERMINATED),
                "is_success": bool(flags[i] & FLAG_SUCCESS),
            }
        self._obs = obs
        return obs, rewards, dones, infos

    def close(self):
        if self._proc.poll() is None:
            self._proc.stdin.close()
            self._proc.wait(timeout=10)

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        raise NotImplementedError(f"DialnavVecEnv has no per-environment method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._get_indices(indices)]

    def seed(self, seed=None):
        # The episode seeds are the pipe's (--seed at start-up).
        return [None for _ in range(self._b)]
