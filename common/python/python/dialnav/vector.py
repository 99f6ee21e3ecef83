"""``RealEstateVectorEnv``: N environments of the paper's domain stepped in
one native call, as a ``gymnasium.vector.VectorEnv``.

- Environment i plays slot i's training episodes of the run seed given to
  ``reset(seed=s)`` — the episodes ``learner local --seed s`` trains on
  with ``ppo.num_envs = N``. ``reset()`` without a seed starts every
  environment's next episode.
- Autoreset is ``AutoresetMode.SAME_STEP``: an environment whose episode
  ends starts its next episode in the same step, so the returned
  observation is the new episode's first; the one that ended it is in
  ``infos["final_obs"]`` (an object array, ``None`` where no episode ended,
  masked by ``infos["_final_obs"]``), with ``infos["final_info"]`` holding
  ``is_success``, ``episode_length`` and ``proximity_rate``.
- Observations are the encoded policy input (``Box``); actions int64
  ``[N]``. With ``copy=False`` the returned arrays are the native buffers,
  overwritten by the next step (fastest); the default copies them.
"""

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dialnav import _spec
from dialnav._native import VecEnv


class RealEstateVectorEnv(VectorEnv):
    """``num_envs`` environments: ``domain``, ``env_config`` and ``method`` as
    for ``RealEstateEnv``."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs=1, domain=None, env_config=None, method="joint", copy=True):
        _spec.check_method(method)
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, not {num_envs!r}")
        self.num_envs = int(num_envs)
        self._env = VecEnv(self.num_envs, domain, env_config, method, 0)
        self.description = self._env.describe()
        self.method = method
        self.copy = copy
        self.render_mode = None
        self.single_observation_space = _spec.encoded_space(self.description)
        self.single_action_space = spaces.Discrete(self.description["num_actions"])
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        (
            self._obs,
            self._rewards,
            self._terminated,
            self._truncated,
            self._final_obs,
            self._success,
            self._length,
            self._proximity,
        ) = self._env.buffers()
        self._seeded = False

    def reset(self, *, seed=None, options=None):
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise ValueError(
                f"seed must be one int (environment i plays slot i of that run seed's streams), not {seed!r}"
            )
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}: SAME_STEP autoreset takes none")
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            seed = _spec.seed_from(self.np_random)
        if seed is not None:
            self._seeded = True
        self._env.reset(None if seed is None else int(seed))
        return self._out(self._obs), {}

    def step(self, actions):
        if not self._seeded:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if actions.dtype != np.int64:
            if not np.issubdtype(actions.dtype, np.integer):
                raise ValueError(f"actions must be integers, not {actions.dtype}")
            actions = actions.astype(np.int64)
        ended = self._env.step(actions)
        infos = {}
        if ended:
            done = self._terminated | self._truncated
            rows = np.flatnonzero(done)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in rows:
                final_obs[i] = self._final_obs[i].copy()
            infos = {
                "final_obs": final_obs,
                "_final_obs": done,
                "final_info": {
                    "is_success": np.where(done, self._success, False),
                    "_is_success": done,
                    "episode_length": np.where(done, self._length, 0),
                    "_episode_length": done,
                    "proximity_rate": np.where(done, self._proximity, 0.0),
                    "_proximity_rate": done,
                },
                "_final_info": done,
            }
        return (
            self._out(self._obs),
            self._out(self._rewards),
            self._out(self._terminated),
            self._out(self._truncated),
            infos,
        )

    def render(self):
        """None: the vector environment has no render mode (render one
        conversation with ``RealEstateEnv(render_mode="ansi")``)."""
        return None

    def last_env_steps(self):
        """Environment steps the last step took over all environments (N,
        or more for DP+P's decisions)."""
        return self._env.last_env_steps()

    def _out(self, array):
        return array.copy() if self.copy else array
