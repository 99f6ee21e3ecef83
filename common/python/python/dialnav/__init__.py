"""dialnav's simulator of the paper's real-estate agent domain, as Gymnasium
environments.

Importing the package registers ``dialnav/RealEstate-v0``:

    import gymnasium as gym
    import dialnav  # noqa: F401  (registers the environment)

    env = gym.make("dialnav/RealEstate-v0", render_mode="ansi")
    envs = gym.make_vec("dialnav/RealEstate-v0", num_envs=256,
                        vectorization_mode="vector_entry_point")

The simulator, tracker and policy input are dialnav's own (Rust, through
``dialnav._native``), so an episode here is the episode ``learner local``
trains on for the same seed. See the package README for the spaces,
seeding and autoreset.
"""

import gymnasium

from dialnav._native import evaluation_episode_seed
from dialnav.env import RealEstateEnv
from dialnav.vector import RealEstateVectorEnv

ENV_ID = "dialnav/RealEstate-v0"

__all__ = ["ENV_ID", "RealEstateEnv", "RealEstateVectorEnv", "evaluation_episode_seed"]

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="dialnav.env:RealEstateEnv",
        vector_entry_point="dialnav.vector:RealEstateVectorEnv",
        # The simulator truncates at its own max_steps (ENV_SPEC §4).
        max_episode_steps=None,
    )
