"""The single environment: Gymnasium's own checker, the spaces, info,
render, seeding and every refusal."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

import dialnav
from dialnav import RealEstateEnv


@pytest.mark.parametrize("obs_type", ["encoded", "raw"])
@pytest.mark.parametrize("method", ["joint", "dp-p"])
def test_gymnasiums_checker_passes(method, obs_type):
    check_env(gym.make(dialnav.ENV_ID, method=method, obs_type=obs_type).unwrapped)
    check_env(gym.make(dialnav.ENV_ID, method=method, obs_type=obs_type, render_mode="ansi").unwrapped)


def test_make_gives_the_registered_env_with_the_papers_spaces():
    env = gym.make(dialnav.ENV_ID)
    assert isinstance(env.unwrapped, RealEstateEnv)
    desc = env.unwrapped.description
    # The paper's domain: 3 rooms × 4 slots; A = E + N (guidance) + N (goto)
    # + stay + report.
    assert len(desc["rooms"]) == 3 and len(desc["entities"]) == 12
    assert env.action_space == gym.spaces.Discrete(12 + 3 + 3 + 2)
    assert env.observation_space.shape == (desc["input_dim"],)
    assert env.observation_space.dtype == np.float32
    dpp = gym.make(dialnav.ENV_ID, method="dp-p")
    assert dpp.action_space == gym.spaces.Discrete(13)
    assert dpp.unwrapped.description["actions"][-1] == "report"


def test_raw_observation_is_the_robots():
    env = RealEstateEnv(obs_type="raw")
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    desc = env.description
    assert obs["robot_room"] == desc["entrance"] and obs["t"] == 0 and obs["feedback"] == 0
    assert obs["user_present"] == (info["user_room"] == info["robot_room"])
    for _ in range(10):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        if terminated or truncated:
            break
        assert desc["rooms"][obs["robot_room"]] == info["robot_room"]
        assert obs["user_present"] == (info["user_room"] == info["robot_room"])


def test_info_names_rooms_and_acts_and_success_at_the_end():
    env = RealEstateEnv()
    _, info = env.reset(seed=3)
    assert set(info) == {"house", "robot_room", "user_room", "episode_seed"}
    names = env.description["actions"]
    report = names.index("report-none")
    obs, reward, terminated, truncated, info = env.step(report)
    assert terminated and not truncated
    assert info["robot_act"] == "report-none-none-none"
    assert info["user_dialog_act"] == "none-none-none-none"
    assert info["user_nav_act"].split("-")[0] in ("stay", "goto")
    assert info["is_success"] is False  # nothing was delivered
    assert reward == 0.0  # a report's reward: the share delivered
    assert len(info["turns"]) == 1


def test_seeds_replay_and_differ():
    def episode(env, seed):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(0)
        out = [obs]
        for _ in range(60):
            obs, r, te, tr, _ = env.step(env.action_space.sample())
            out.append(np.append(obs, r))
            if te or tr:
                break
        return out

    a, b = RealEstateEnv(), RealEstateEnv()
    first = episode(a, 7)
    assert all(np.array_equal(x, y) for x, y in zip(first, episode(b, 7), strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(first, episode(b, 8), strict=False))
    # reset() without a seed continues the stream: a new episode.
    _, i1 = a.reset(seed=7)
    _, i2 = a.reset()
    assert i1["episode_seed"] != i2["episode_seed"]


def test_episode_seed_option_plays_that_episode():
    env = RealEstateEnv()
    seed = dialnav.evaluation_episode_seed(1, 5)
    _, info = env.reset(options={"episode_seed": seed})
    assert info["episode_seed"] == seed
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"episode": 5})


def test_dp_p_decisions_take_the_planners_steps():
    env = RealEstateEnv(method="dp-p")
    env.reset(seed=0)
    desc = env.description
    far = next(i for i, e in enumerate(desc["entities"]) if e["room"] != desc["rooms"][desc["entrance"]])
    _, _, terminated, truncated, info = env.step(far)
    assert not (terminated or truncated)
    turns = info["turns"]
    assert turns[0]["robot_act"].startswith("guidance-")
    assert turns[-1]["robot_act"].startswith("inform-") or len(turns) > 1


def test_render_prints_the_task_then_each_turn_then_the_outcome():
    env = RealEstateEnv(render_mode="ansi")
    env.reset(seed=2)
    start = env.render()
    assert start.startswith("episode seed 0x") and "the user requires" in start and "start: robot in" in start
    env.step(env.description["actions"].index("stay-none"))
    turn = env.render()
    assert turn.startswith("t= 1  Robot: [stay-none-none-none]")
    env.step(env.description["actions"].index("report-none"))
    assert "outcome: failure after 2 steps (reported)" in env.render()
    assert RealEstateEnv().render() is None


def test_refusals_name_what_was_wrong(six_rooms, tmp_path):
    env = RealEstateEnv()
    with pytest.raises(ResetNeeded):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not in Discrete"):
        env.step(20)
    with pytest.raises(ValueError, match="not in Discrete"):
        env.step(-1)
    env.step(env.description["actions"].index("report-none"))
    with pytest.raises(ResetNeeded, match="episode is over"):
        env.step(0)
    with pytest.raises(ValueError, match="method 'joint-policy'"):
        RealEstateEnv(method="joint-policy")
    with pytest.raises(ValueError, match="obs_type 'pixels'"):
        RealEstateEnv(obs_type="pixels")
    with pytest.raises(ValueError, match="render_mode 'human'"):
        RealEstateEnv(render_mode="human")
    with pytest.raises(ValueError, match="unknown field `p_hear`"):
        RealEstateEnv(env_config={"p_hear": 0.5})
    with pytest.raises(ValueError, match="p_hear_same_room"):
        RealEstateEnv(env_config={"p_hear_same_room": 1.5})
    with pytest.raises(ValueError, match="max_steps"):
        RealEstateEnv(env_config={"max_steps": "long"})
    missing = tmp_path / "nope.toml"
    with pytest.raises(ValueError, match="nope.toml"):
        RealEstateEnv(domain=missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("schema_version = 1\nrooms = 3\n")
    with pytest.raises(ValueError, match="bad.toml"):
        RealEstateEnv(domain=bad)
    # A good domain and config work, from a path or a dict.
    six = RealEstateEnv(domain=six_rooms, env_config={"max_steps": 80, "p_nav_success": 1})
    assert len(six.description["rooms"]) == 6 and six.description["max_steps"] == 80
    config = tmp_path / "env.toml"
    config.write_text("max_steps = 30\n")
    assert RealEstateEnv(env_config=config).description["max_steps"] == 30
