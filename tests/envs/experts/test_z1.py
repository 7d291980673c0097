"""The Z1's spatula Sort expert: the dish slides under a cube and lifts it, the roll drops it into its container."""

import mujoco
import numpy as np
import pytest

from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts import ToolScoopExpert, make_expert
from lerobot_egox.envs.experts.z1 import ToolSortExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.tasks import bodies_touched_by_robot, robot_body_mask, set_free_pose

SEED = 0  # four cubes; containers at y -0.225 (blue), -0.075 (red), 0.075 (green), 0.225 (yellow)


def one_cube_env(color: str, xy=(0.36, 0.0)) -> tuple[EgoXEnv, ToolSortExpert, int]:
    """The id Sort env with the cube of ``color`` at ``xy`` and the other cubes parked off the table."""
    env = EgoXEnv("z1", "sort", "id", obs_type="agent_pos")
    env.reset(seed=SEED)
    blocks = env.task_obj.blocks
    index = next(i for i, b in enumerate(blocks) if b.color == color)
    for i, block in enumerate(blocks):
        pos = (*xy, TABLE_HEIGHT + block.half + 1e-4) if i == index else (-1.0, 0.3 * i, block.half)
        set_free_pose(env.model, env.data, block.body, pos)
    mujoco.mj_forward(env.model, env.data)
    return env, ToolSortExpert(env, np.random.default_rng(SEED)), index


def run_queue(env: EgoXEnv, expert: ToolSortExpert, extra: int = 0) -> None:
    """Step until the expert's queued key poses are done (plus ``extra`` steps)."""
    while expert._queue or expert._segment:
        env.step(expert.act())
    for _ in range(extra):
        env.step(expert.action())


def test_make_expert_per_task():
    sort_env = EgoXEnv("z1", "sort", "id", obs_type="agent_pos")
    sort_env.reset(seed=SEED)
    scoop_env = EgoXEnv("z1", "scoop", "id", obs_type="agent_pos")
    scoop_env.reset(seed=SEED)
    assert isinstance(make_expert(sort_env, np.random.default_rng(0)), ToolSortExpert)
    assert isinstance(make_expert(scoop_env, np.random.default_rng(0)), ToolScoopExpert)


@pytest.mark.parametrize("heading", [0.0, 0.5])
def test_dish_slides_under_a_cube_and_lifts_it(heading):
    env, expert, index = one_cube_env("red")
    block = env.task_obj.blocks[index]
    start = env.data.body(block.body).xpos.copy()
    expert._scoop(block, heading)
    run_queue(env, expert)
    pos = env.data.body(block.body).xpos
    assert expert._on_dish(block)
    assert pos[2] > start[2] + 0.05  # lifted with the dish, not pushed along the table
    assert np.linalg.norm(pos[:2] - start[:2]) < 0.08
    assert env._info()["lifted"] > 0


@pytest.mark.parametrize("color", ["blue", "green", "yellow"])  # the near-right, middle and far-left containers
def test_roll_drops_the_cube_into_its_container(color):
    env, expert, index = one_cube_env(color)
    block = env.task_obj.blocks[index]
    expert._scoop(block, 0.0)
    run_queue(env, expert)
    expert._dump(block)
    run_queue(env, expert, extra=10)
    task = env.task_obj
    touched = bodies_touched_by_robot(env.model, env.data, robot_body_mask(env.model))
    assert task.placed(env.model, env.data, block)
    assert env.model.body(block.body).id not in touched  # the dish has backed off


def test_approach_clearance_sees_a_cube_in_the_way():
    env, expert, index = one_cube_env("red")
    block = env.task_obj.blocks[index]
    xy = env.data.body(block.body).xpos[:2].copy()
    ahead = [(xy + np.array([0.09, 0.0]), 0.03)]  # a cube in front (cubes are at least 8.5 cm apart), along +x
    assert expert._clearance(xy, block.half, 0.0, ahead) < 0  # pushing along +x runs into it
    assert expert._clearance(xy, block.half, np.pi / 2, ahead) > 0  # pushing along +y passes it


def test_tool_passes_the_table_but_not_a_cube():
    """The dish's lip may go under the table surface (a sharp lip), but the dish still pushes cubes."""
    env, _, _ = one_cube_env("red")
    model = env.model
    tool = model.body("tool_scoop").id
    excluded = {(sig >> 16, sig & 0xFFFF) for sig in model.exclude_signature}
    assert (0, tool) in excluded or (tool, 0) in excluded  # world (table) vs tool
    assert not any(model.body(b).name.startswith("obj_") for pair in excluded for b in pair)
