"""``Sb3VecEnv``: the native vector environment as a Stable-Baselines3
``VecEnv`` (install the ``sb3`` extra), so that sb3 and sb3-contrib
algorithms — RecurrentPPO among them — train on dialnav's simulator:

    from sb3_contrib import RecurrentPPO
    from dialnav.sb3 import Sb3VecEnv

    env = Sb3VecEnv(num_envs=32)
    RecurrentPPO("MlpLstmPolicy", env, seed=0).learn(100_000)

Stable-Baselines3's conventions: an ended episode's environment is reset in
the same step, its last observation is ``infos[i]["terminal_observation"]``,
a step-limit end is flagged ``infos[i]["TimeLimit.truncated"]`` (sb3
bootstraps from it) and ``infos[i]["is_success"]`` says whether the episode
succeeded. ``seed(s)`` (sb3 calls it with the algorithm's seed) makes the
next ``reset()`` start the episodes of run seed ``s``.
"""

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from dialnav.vector import RealEstateVectorEnv


class Sb3VecEnv(VecEnv):
    """``num_envs`` environments; the other arguments as for
    ``RealEstateVectorEnv``."""

    def __init__(self, num_envs=32, domain=None, env_config=None, method="joint", seed=0):
        self.env = RealEstateVectorEnv(num_envs, domain, env_config, method, copy=False)
        self._seed = seed
        self._actions = None
        self.render_mode = None
        super().__init__(num_envs, self.env.single_observation_space, self.env.single_action_space)

    def seed(self, seed=None):
        if seed is not None:
            self._seed = int(seed)
        return [self._seed for _ in range(self.num_envs)]

    def reset(self):
        obs, _ = self.env.reset(seed=self._seed)
        self._seed = None
        return obs.copy()

    def step_async(self, actions):
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

    def step_wait(self):
        obs, rewards, terminated, truncated, infos = self.env.step(self._actions)
        dones = terminated | truncated
        out = [{} for _ in range(self.num_envs)]
        if infos:
            final = infos["final_info"]
            for i in np.flatnonzero(dones):
                out[i] = {
                    "terminal_observation": infos["final_obs"][i],
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                    "is_success": bool(final["is_success"][i]),
                }
        return obs.copy(), rewards.copy(), dones, out

    def close(self):
        self.env.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        raise AttributeError(f"Sb3VecEnv has no per-environment method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._get_indices(indices)]
