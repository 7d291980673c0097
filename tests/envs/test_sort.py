import mujoco
import numpy as np

from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.sort import COLORS
from lerobot_egox.envs.tasks import set_free_pose


def test_blocks_are_in_the_rectangle_with_matching_containers():
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    for seed in range(5):
        env.reset(seed=seed)
        task = env.task_obj
        assert 2 <= len(task.blocks) <= 4
        assert {b.color for b in task.blocks} == set(task.containers) <= set(COLORS["id"])
        for block in task.blocks:
            x, y, z = env.data.body(block.body).xpos
            assert 0.30 <= x <= 0.42 and -0.16 <= y <= 0.16 and abs(z - TABLE_HEIGHT - block.half) < 2e-3


def test_ood_uses_held_out_colours_and_positions():
    env = EgoXEnv("xarm7", "sort", "ood", obs_type="agent_pos")
    env.reset(seed=0)
    task = env.task_obj
    assert set(task.containers) <= set(COLORS["ood"])
    for block in task.blocks:
        x = env.data.body(block.body).xpos[0]
        assert not 0.30 < x < 0.42


def test_score_reads_object_states():
    """Dropping every block into its container (in the test, by setting states) gives placement credit only."""
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    env.reset(seed=2)
    task, model, data = env.task_obj, env.model, env.data
    for block in task.blocks:
        centre = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]]
        set_free_pose(model, data, block.body, (centre[0], centre[1], TABLE_HEIGHT + 0.02 + block.half))
    for _ in range(200):
        mujoco.mj_step(model, data)
    result = task.evaluate(model, data)
    assert result.is_success and result.credits["placed"] == 1.0
    assert result.credits["touched"] == 0.0 and np.isclose(result.score, 1 / 3 + result.credits["lifted"] / 3)
    wrong = task.blocks[0]
    other = next(c for c in task.containers if c != wrong.color)
    centre = data.mocap_pos[model.body(task.containers[other]).mocapid[0]]
    set_free_pose(model, data, wrong.body, (centre[0], centre[1], TABLE_HEIGHT + 0.02 + wrong.half))
    for _ in range(200):
        mujoco.mj_step(model, data)
    assert not task.evaluate(model, data).is_success
