"""``RealEstateEnv``: one environment of the paper's domain as a
``gymnasium.Env``.

- ``reset(seed=s)`` starts the first episode of the run seed ``s``'s
  stream, ``reset()`` the stream's next one: the episodes environment 0 of
  ``learner local --seed s`` plays. ``options={"episode_seed": k}`` plays
  the episode of seed ``k`` itself (``dialnav.evaluation_episode_seed(set,
  i)`` gives the evaluation sets' seeds).
- ``step(a)``: ``terminated`` when the robot reports, ``truncated`` at
  ``max_steps`` (ENV_SPEC §4). DP+P's step is a dialog decision, carried out
  by the planner over one or more environment steps (``info["turns"]``).
- ``info``: the house, the robot's and the user's rooms, the robot's act,
  the user's dialog and navigation acts (the paper's
  ``intent-domain-slot-value``), ``turns`` and ``is_success``.
- ``render_mode="ansi"``: ``render()`` gives the turn as ``learner
  transcript`` prints it.
"""

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from dialnav import _spec
from dialnav._native import SingleEnv


class RealEstateEnv(gym.Env):
    """One environment: ``domain`` a domain TOML file (None: the paper's),
    ``env_config`` a dict of the ``[env]`` fields or a TOML file (None:
    ENV_SPEC's defaults), ``method`` ``"joint"`` or ``"dp-p"``, ``obs_type``
    ``"encoded"`` (the policy input, a ``Box``) or ``"raw"`` (the robot's
    observation, a ``Dict``)."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, domain=None, env_config=None, method="joint", obs_type="encoded", render_mode=None):
        _spec.check_method(method)
        if obs_type not in _spec.OBS_TYPES:
            raise ValueError(f"obs_type {obs_type!r} is not one of {', '.join(map(repr, _spec.OBS_TYPES))}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']} or None")
        self._env = SingleEnv(domain, env_config, method, 0)
        self.description = self._env.describe()
        self.method = method
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.observation_space = (
            _spec.encoded_space(self.description) if obs_type == "encoded" else _spec.raw_space(self.description)
        )
        self.action_space = spaces.Discrete(self.description["num_actions"])
        self._seeded = False
        self._last = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        episode_seed = options.pop("episode_seed", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}: the one option is 'episode_seed'")
        if seed is None and not self._seeded:
            seed = _spec.seed_from(self.np_random)
        if seed is not None:
            self._seeded = True
        self._env.reset(seed, episode_seed)
        self._last = None
        house, robot, user = self._env.rooms()
        info = {"house": house, "robot_room": robot, "user_room": user, "episode_seed": self._env.episode_seed}
        return self._observation(), info

    def step(self, action):
        if not self._seeded:
            raise ResetNeeded("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        try:
            reward, terminated, truncated, success = self._env.step(int(action))
        except RuntimeError as e:
            raise ResetNeeded(str(e)) from None
        turns = self._env.turns()
        last = turns[-1]
        house, robot, user = self._env.rooms()
        info = {
            "house": house,
            "robot_room": robot,
            "user_room": user,
            "robot_act": last["robot_act"],
            "user_dialog_act": last["user_dialog_act"],
            "user_nav_act": last["user_nav_act"],
            "turns": turns,
            "is_success": bool(success),
        }
        return self._observation(), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode == "ansi":
            return self._env.render() + "\n"
        return None

    def _observation(self):
        if self.obs_type == "encoded":
            out = np.empty(self.observation_space.shape, dtype=np.float32)
            self._env.write_input(out)
            return out
        robot_room, user_present, feedback, t = self._env.raw_observation()
        return {
            "robot_room": np.int64(robot_room),
            "user_present": np.int64(user_present),
            "feedback": np.int64(feedback),
            "t": np.int64(t),
        }
