"""The native vector environment: what Gymnasium's vector environments
promise (spaces, dtypes, SAME_STEP autoreset, seeding) and that its
episodes are the single environment's."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import dialnav
from dialnav import RealEstateEnv, RealEstateVectorEnv


def make(n, **kw):
    return gym.make_vec(dialnav.ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **kw)


def test_make_vec_gives_the_native_vector_env_with_batched_spaces():
    envs = make(4)
    assert isinstance(envs, RealEstateVectorEnv)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    d = envs.single_observation_space.shape[0]
    assert envs.observation_space == gym.spaces.Box(0.0, 1.0, (4, d), np.float32)
    assert envs.action_space == gym.spaces.MultiDiscrete([20] * 4)
    obs, info = envs.reset(seed=0)
    assert obs.shape == (4, d) and obs.dtype == np.float32 and info == {}
    assert envs.observation_space.contains(obs)
    obs, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
    assert obs.shape == (4, d) and obs.dtype == np.float32
    assert rewards.shape == (4,) and rewards.dtype == np.float32
    assert terminated.dtype == np.bool_ and truncated.dtype == np.bool_
    assert isinstance(infos, dict)
    assert make(3, method="dp-p").single_action_space == gym.spaces.Discrete(13)


def test_same_step_autoreset_reports_the_final_observation():
    envs = RealEstateVectorEnv(8)
    envs.reset(seed=1)
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(300):
        obs, rewards, terminated, truncated, infos = envs.step(rng.integers(0, 20, 8))
        done = terminated | truncated
        assert not (terminated & truncated).any()
        if not done.any():
            assert infos == {}
            continue
        ended += done.sum()
        assert np.array_equal(infos["_final_obs"], done) and np.array_equal(infos["_final_info"], done)
        final = infos["final_info"]
        for i in range(8):
            if done[i]:
                # The observation is the next episode's first: t = 0, no
                # previous action.
                assert obs[i, -1] == 0.0
                assert infos["final_obs"][i].shape == obs[i].shape
                assert infos["final_obs"][i][-1] > 0.0
                assert 1 <= final["episode_length"][i] <= 50
                if truncated[i]:
                    assert final["episode_length"][i] == 50 and not final["is_success"][i]
            else:
                assert infos["final_obs"][i] is None
                assert not final["_is_success"][i]
    assert ended > 30


def test_same_seed_same_episodes_other_seed_others():
    def run(seed, n=16, steps=200):
        envs = RealEstateVectorEnv(n)
        out = [envs.reset(seed=seed)[0]]
        rng = np.random.default_rng(5)
        for _ in range(steps):
            obs, r, te, tr, _ = envs.step(rng.integers(0, 20, n))
            out += [obs, r, te, tr]
        return out

    a = run(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, run(3), strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, run(4), strict=True))


def test_reset_without_seed_starts_each_environments_next_episode():
    envs = RealEstateVectorEnv(4)
    first, _ = envs.reset(seed=9)
    again, _ = envs.reset(seed=9)
    assert np.array_equal(first, again)
    envs.step(np.full(4, 19))  # report everywhere: every episode ends
    after_report = envs._obs.copy()
    envs.reset(seed=9)
    nxt, _ = envs.reset()
    assert np.array_equal(nxt, after_report)


@pytest.mark.parametrize("method", ["joint", "dp-p"])
def test_each_environment_plays_the_single_environments_stream(method):
    """Environment 0 of a vector env seeded s is the single env seeded s."""
    n = 4
    vec = RealEstateVectorEnv(n, method=method)
    single = RealEstateEnv(method=method)
    obs, _ = vec.reset(seed=11)
    one, _ = single.reset(seed=11)
    a = single.action_space.n
    rng = np.random.default_rng(2)
    for _ in range(500):
        assert np.array_equal(obs[0], one)
        actions = rng.integers(0, a, n)
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        one, reward, te, tr, _ = single.step(actions[0])
        assert (reward, te, tr) == (rewards[0], terminated[0], truncated[0])
        if te or tr:
            assert np.array_equal(infos["final_obs"][0], one)
            one, _ = single.reset()


def test_copy_false_hands_out_the_native_buffers():
    envs = RealEstateVectorEnv(2, copy=False)
    obs, _ = envs.reset(seed=0)
    obs2, *_ = envs.step(np.zeros(2, dtype=np.int64))
    assert obs is obs2
    copied = RealEstateVectorEnv(2)
    o1, _ = copied.reset(seed=0)
    o2, *_ = copied.step(np.zeros(2, dtype=np.int64))
    assert o1 is not o2


def test_refusals_change_nothing():
    envs = RealEstateVectorEnv(3)
    with pytest.raises(RuntimeError, match="reset"):
        envs.step(np.zeros(3, dtype=np.int64))
    obs, _ = envs.reset(seed=0)
    with pytest.raises(ValueError, match="action 20 of environment 1 is out of range"):
        envs.step(np.array([0, 20, 0]))
    with pytest.raises(ValueError, match="action -1 of environment 2"):
        envs.step(np.array([0, 0, -1]))
    with pytest.raises(ValueError, match="expected 3 actions"):
        envs.step(np.array([0, 0]))
    with pytest.raises(ValueError, match="integers"):
        envs.step(np.array([0.5, 0, 0]))
    assert np.array_equal(envs._obs, obs)
    with pytest.raises(ValueError, match="one int"):
        envs.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="num_envs"):
        RealEstateVectorEnv(0)
    with pytest.raises(ValueError, match="method"):
        RealEstateVectorEnv(2, method="dpp")


def test_gymnasiums_vector_wrappers_and_its_own_vectorizations_work():
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    envs = RecordEpisodeStatistics(make(4))
    envs.reset(seed=0)
    lengths = []
    for _ in range(200):
        _, _, terminated, truncated, info = envs.step(np.full(4, 19))  # report: every episode ends
        if "episode" in info:
            lengths += list(info["episode"]["l"][info["_episode"]])
    assert lengths and set(lengths) == {1}
    assert envs.render() is None
    envs.close()
    for mode in ("sync", "async"):
        other = gym.make_vec(dialnav.ENV_ID, num_envs=2, vectorization_mode=mode)
        obs, _ = other.reset(seed=0)
        assert obs.shape == (2, other.single_observation_space.shape[0])
        other.close()
