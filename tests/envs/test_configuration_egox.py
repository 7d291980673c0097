import gymnasium as gym
import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import NEW_ROLLOUT_OPTION

from lerobot_egox import layout
from lerobot_egox.envs import EgoXEnvConfig
from lerobot_egox.envs.configuration_egox import split_task_group_name, task_group_name
from lerobot_egox.envs.registration import SIMULATED, VARIANTS, gym_id


def test_registered_choice_and_fields():
    cls = EnvConfig.get_choice_class("egox")
    assert cls is EgoXEnvConfig
    cfg = EgoXEnvConfig(embodiment="xarm7", task="scoop", variant="ood", image_size=(64, 80), episode_length=7)
    assert cfg.type == "egox"
    assert cfg.gym_id == "egox/xarm7-scoop-ood-v0" and cfg.gym_id in gym.registry
    assert cfg.features["pixels/main"].shape == (64, 80, 3)
    assert cfg.features["agent_pos"].shape == (layout.STATE.size,)
    assert cfg.features["action"].shape == (layout.ACTION.size,)
    assert cfg.gym_kwargs["max_episode_steps"] == 7
    assert set(cfg.features) <= set(cfg.features_map)
    assert cfg.fps == layout.FPS


def test_every_simulated_combination_is_registered():
    for emb, tasks in SIMULATED.items():
        for task in tasks:
            for variant in VARIANTS:
                assert gym_id(emb, task, variant) in gym.registry
                assert EgoXEnvConfig(embodiment=emb, task=task, variant=variant).gym_id == gym_id(emb, task, variant)


def test_unsimulated_pairs_raise(monkeypatch):
    monkeypatch.setitem(SIMULATED, "z1", ("scoop",))  # every simulated embodiment has every task now
    with pytest.raises(ValueError, match="not simulated for z1"):
        EgoXEnvConfig(embodiment="z1", task="sort")


@pytest.mark.parametrize(
    ("field", "value"), [("embodiment", "robby"), ("task", "juggle"), ("variant", "hard"), ("fps", 30)]
)
def test_bad_values_raise(field, value):
    with pytest.raises(ValueError, match=field):
        EgoXEnvConfig(**{field: value})


def test_create_envs_reports_the_env_under_its_embodiment_task_and_variant():
    cfg = EgoXEnvConfig(embodiment="z1", task="scoop", variant="ood", image_size=(32, 32), episode_length=3)
    envs = cfg.create_envs(n_envs=1)
    try:
        assert list(envs) == ["z1_scoop_ood"] and list(envs["z1_scoop_ood"]) == [0]
        observation, _ = envs["z1_scoop_ood"][0].reset(seed=0)
        assert observation["agent_pos"].shape == (1, layout.STATE.size)
    finally:
        envs["z1_scoop_ood"][0].close()


def test_a_sub_env_whose_episode_has_ended_stays_frozen_until_a_new_rollout():
    """LeRobot's rollout steps every sub-env until the batch's last episode ends and counts one step past each end:
    an ended sub-env replays its terminal transition with reward 0 and simulates nothing (no new episode)."""
    cfg = EgoXEnvConfig(embodiment="z1", task="scoop", image_size=(32, 32), episode_length=3)
    env = cfg.create_envs(n_envs=2)[cfg.task_group][0]
    sims = [sub_env.unwrapped for sub_env in env.envs]
    action = np.zeros((2, layout.ACTION.size), dtype=np.float32)
    try:
        env.reset(seed=[0, 1], options={NEW_ROLLOUT_OPTION: True})
        for _ in range(3):
            last, _, _, truncated, _ = env.step(action)
        assert truncated.all()
        ended_at = [sim.data.time for sim in sims]
        for _ in range(2):
            observation, reward, *_ = env.step(action)
            assert [sim.data.time for sim in sims] == ended_at
            np.testing.assert_array_equal(observation["agent_pos"], last["agent_pos"])
            np.testing.assert_array_equal(reward, 0.0)
        env.reset(seed=[0, 1], options={NEW_ROLLOUT_OPTION: True})
        env.step(action)
        assert all(sim.data.time < end for sim, end in zip(sims, ended_at, strict=True))
    finally:
        env.close()


def test_task_group_names_split_back_into_embodiment_task_and_variant():
    for emb, tasks in SIMULATED.items():
        for task in tasks:
            for variant in VARIANTS:
                assert split_task_group_name(task_group_name(emb, task, variant)) == (emb, task, variant)
    with pytest.raises(ValueError, match="'egox' does not name an EgoX embodiment"):
        split_task_group_name("egox")
