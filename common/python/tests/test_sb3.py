"""sb3-contrib's RecurrentPPO trains on the native vector environment
through dialnav.sb3.Sb3VecEnv, and its episodes reach sb3's callbacks with
success flags."""

import numpy as np
import torch
from sb3_contrib import RecurrentPPO
from stable_baselines3.common.callbacks import BaseCallback

from dialnav.sb3 import Sb3VecEnv


class Ended(BaseCallback):
    def __init__(self):
        super().__init__()
        self.infos = []

    def _on_step(self):
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if done:
                self.infos.append(info)
        return True


def small_model(env, n_steps, batch_size, n_epochs, width, seed):
    """A small RecurrentPPO: one torch thread, an LSTM of `width`."""
    torch.set_num_threads(1)
    return RecurrentPPO(
        "MlpLstmPolicy",
        env,
        n_steps=n_steps,
        batch_size=batch_size,
        n_epochs=n_epochs,
        policy_kwargs=dict(lstm_hidden_size=width, net_arch=dict(pi=[width], vf=[width])),
        seed=seed,
        device="cpu",
    )


def test_recurrent_ppo_trains_on_the_vector_env():
    env = Sb3VecEnv(num_envs=8, seed=0)
    model = small_model(env, n_steps=64, batch_size=256, n_epochs=2, width=32, seed=0)
    ended = Ended()
    model.learn(total_timesteps=2048, callback=ended)
    assert model.num_timesteps == 2048
    assert len(ended.infos) > 20
    for info in ended.infos:
        assert set(info) == {"terminal_observation", "TimeLimit.truncated", "is_success"}
        assert info["terminal_observation"].shape == env.observation_space.shape
    obs = env.reset()
    actions, _ = model.predict(obs, state=None, episode_start=np.ones(8, dtype=bool), deterministic=True)
    assert actions.shape == (8,) and env.action_space.contains(actions[0])


def test_the_same_seed_trains_the_same_policy():
    def train():
        model = small_model(Sb3VecEnv(num_envs=4, seed=0), n_steps=32, batch_size=64, n_epochs=1, width=16, seed=3)
        model.learn(total_timesteps=256)
        return torch.cat([p.detach().flatten() for p in model.policy.parameters()])

    assert torch.equal(train(), train())
