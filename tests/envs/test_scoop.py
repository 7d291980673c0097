"""Scoop scoring from object states alone: particles in the bin, particles collected in the lifted dish, the scoop
returned to the ledge, and success."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lerobot_egox.envs import scoop
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.tasks import set_free_pose


@pytest.fixture(scope="module")
def env() -> EgoXEnv:
    return EgoXEnv("xarm7", "scoop", "id", obs_type="agent_pos")


def placed(env: EgoXEnv, where: dict[int, np.ndarray], scoop_pos: np.ndarray | None = None, quat=(1.0, 0, 0, 0)):
    """Reset, put particle ``i`` at ``where[i]`` (the others stay in the box) and the scoop at ``scoop_pos``, and
    recompute the positions without stepping the physics."""
    env.reset(seed=0)
    task, model, data = env.task_obj, env.model, env.data
    for i, pos in where.items():
        set_free_pose(model, data, task.particles[i], pos)
    if scoop_pos is not None:
        set_free_pose(model, data, "obj_scoop", scoop_pos, quat)
    mujoco.mj_forward(model, data)
    return task


def test_a_fresh_episode_scores_nothing(env):
    env.reset(seed=0)
    outcome = env.task_obj.evaluate(env.model, env.data)
    assert outcome.credits == {"grasped": 0.0, "collected": 0.0, "in_bin": 0.0, "returned": 0.0}
    assert not outcome.is_success


def test_particles_in_the_bin_count_up_to_the_success_fraction(env):
    env.reset(seed=0)
    task = env.task_obj
    n = len(task.particles)
    centre = task.bin_pos(env.model, env.data)
    k = 2
    task = placed(env, {i: centre + np.array([0.01 * i, 0.0, 0.02]) for i in range(k)})
    outcome = task.evaluate(env.model, env.data)
    assert task.in_bin(env.model, env.data).sum() == k
    assert outcome.credits["in_bin"] == pytest.approx(min(1.0, k / n / scoop.SUCCESS_FRACTION))
    # Enough in the bin, but the scoop was never grasped and returned: no success.
    grid = [centre + np.array([0.02 * (i % 7 - 3), 0.02 * (i // 7 - 3), 0.02]) for i in range(n)]  # 7 x 7, 2 cm apart
    task = placed(env, dict(enumerate(grid)))
    outcome = task.evaluate(env.model, env.data)
    assert outcome.credits["in_bin"] == 1.0 and outcome.credits["returned"] == 0.0 and not outcome.is_success


def test_particles_count_as_collected_only_in_the_lifted_dish(env):
    env.reset(seed=0)
    rest = env.task_obj.rest_pose(env.model, env.data)
    in_dish = np.array([0.0, 0.0, 0.01])  # above the dish floor, in the scoop frame (level scoop)
    task = placed(env, {0: rest + in_dish}, scoop_pos=rest)
    assert task.in_dish(env.data)[0]
    assert task.evaluate(env.model, env.data).credits["collected"] == 0.0  # resting on the ledge: not lifted
    lifted = rest + np.array([0.0, 0.0, 0.05])
    task = placed(env, {0: lifted + in_dish, 1: lifted + np.array([0.1, 0.0, 0.01])}, scoop_pos=lifted)
    assert task.in_dish(env.data)[:2].tolist() == [True, False]
    n = len(task.particles)
    assert task.evaluate(env.model, env.data).credits["collected"] == pytest.approx(1 / n / scoop.SUCCESS_FRACTION)


def test_the_scoop_is_returned_only_upright_on_the_ledge(env):
    env.reset(seed=0)
    rest = env.task_obj.rest_pose(env.model, env.data)
    task = placed(env, {}, scoop_pos=rest)
    assert task.returned(env.model, env.data, touched=set())
    scoop_id = env.model.body("obj_scoop").id
    assert not task.returned(env.model, env.data, touched={scoop_id})  # still held
    task = placed(env, {}, scoop_pos=rest + np.array([0.0, 0.12, 0.0]))  # in the box, not on the ledge
    assert not task.returned(env.model, env.data, touched=set())
    tilted = (np.cos(0.3), 0.0, np.sin(0.3), 0.0)  # pitched 0.6 rad
    task = placed(env, {}, scoop_pos=rest, quat=tilted)
    assert not task.returned(env.model, env.data, touched=set())
