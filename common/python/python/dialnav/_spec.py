"""What the environment and the vector environment share: the checked
constructor arguments and the spaces of a simulator."""

import numpy as np
from gymnasium import spaces

METHODS = ("joint", "dp-p")
OBS_TYPES = ("encoded", "raw")


def check_method(method):
    """The method, checked: ``joint`` (all A actions) or ``dp-p`` (E informs
    and report, the planner navigating)."""
    if method not in METHODS:
        raise ValueError(f"method {method!r} is not one of {', '.join(map(repr, METHODS))}")
    return method


def encoded_space(desc):
    """The policy input (ENV_SPEC §6): one-hot blocks and t / max_steps."""
    return spaces.Box(0.0, 1.0, shape=(desc["input_dim"],), dtype=np.float32)


def raw_space(desc):
    """What the robot observes (ENV_SPEC §5)."""
    return spaces.Dict(
        {
            "robot_room": spaces.Discrete(len(desc["rooms"])),
            "user_present": spaces.Discrete(2),
            "feedback": spaces.Discrete(3),
            "t": spaces.Discrete(desc["max_steps"] + 1),
        }
    )


def seed_from(np_random):
    """A run seed drawn from Gymnasium's generator (for a first reset
    without a seed)."""
    return int(np_random.integers(0, 2**63))
