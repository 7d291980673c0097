"""The LocoMan model: kinematic trunk driven by the body-pose action, the leg arm's reach, the gripper."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lerobot_egox import geometry, layout
from lerobot_egox.envs.egox_env import EgoXEnv, model_qadr
from lerobot_egox.envs.experts import make_expert
from lerobot_egox.envs.experts.base import PALM_DOWN
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.robots.locoman import FOOT_RADIUS, GRIPPER, LEGS, leg_joints

OFFSETS = layout.ACTION.offsets


@pytest.fixture
def env():
    env = EgoXEnv("locoman", "sort", "id", obs_type="agent_pos")
    env.reset(seed=0)
    yield env
    env.close()


def action(env: EgoXEnv, fu0_from_fu: np.ndarray, world_ee: np.ndarray, grip: float = 0.0) -> np.ndarray:
    """An EgoX action: F_u target relative to the start, the EE target (world) in that F_u, the gripper level."""
    out = np.zeros(layout.ACTION.size)
    out[OFFSETS["body_pose"]] = geometry.pose9_from_transform(fu0_from_fu)
    world_fu = env.world_from_fu0 @ fu0_from_fu
    out[OFFSETS["right_ee_pose"]] = geometry.pose9_from_transform(geometry.se3_inverse(world_fu) @ world_ee)
    ee = env.robot.effector("right")
    opened = env.controller.keypoints(ee, np.array(ee.open_posture))
    closed = env.controller.keypoints(ee, np.array(ee.closed_posture))
    keypoints = ((1 - grip) * opened + grip * closed).reshape(-1)
    start = OFFSETS["right_ee_keypoints"].start
    out[start : start + keypoints.size] = keypoints
    return out


def test_body_pose_action_walks_the_trunk_and_the_standing_legs_keep_their_posture(env):
    trunk0 = env.data.body("trunk").xpos.copy()
    standing = [j for leg in LEGS[1:] for j in leg_joints(leg)]
    stand = np.array([env.data.qpos[model_qadr(env.model, j)] for j in standing])
    target = geometry.se3(geometry.rot_z(0.3), np.array([0.08, -0.12, 0.0]))
    world_ee = (
        env.world_from_fu0
        @ target
        @ geometry.se3_inverse(env.world_from_fu0)
        @ env.world_from_site("right_gripper_site")
    )
    for _ in range(40):
        env.step(action(env, target, world_ee))
    fu0_from_fu = geometry.se3_inverse(env.world_from_fu0) @ env.world_from_fu()
    np.testing.assert_allclose(fu0_from_fu[:3, 3], target[:3, 3], atol=0.005)
    assert abs(np.arctan2(fu0_from_fu[1, 0], fu0_from_fu[0, 0]) - 0.3) < 0.01
    assert np.linalg.norm(env.data.body("trunk").xpos - trunk0) > 0.1
    moved = np.array([env.data.qpos[model_qadr(env.model, j)] for j in standing])
    np.testing.assert_allclose(moved, stand, atol=0.02)


@pytest.mark.parametrize("x", [0.28, 0.45])
@pytest.mark.parametrize("y", [-0.2, 0.2])
def test_the_leg_arm_reaches_top_down_grasps_across_the_work_area_from_behind(env, x, y):
    shoulder = env.data.body("FR_thigh").xpos  # walk the thigh joint 0.22 m behind the grasp, at most to x 0.17
    body = geometry.se3(np.eye(3), np.array([min(x - 0.22, 0.17) - shoulder[0], y - shoulder[1], 0.0]))
    world_ee = geometry.se3(PALM_DOWN, np.array([x, y, TABLE_HEIGHT + 0.05]))
    for _ in range(30):
        env.step(action(env, body, world_ee))
    site = env.world_from_site("right_gripper_site")
    assert np.linalg.norm(site[:3, 3] - world_ee[:3, 3]) < 0.01
    assert geometry.rotation_error(site[:3, :3].T @ world_ee[:3, :3]).max() < 0.05


def test_finger_b_mirrors_finger_a_and_the_gripper_opens_and_closes(env):
    grip = env.robot.effector("right")
    world_ee = env.world_from_site(grip.ee_site)
    for level, opening in ((0.0, GRIPPER.max_opening), (1.0, 0.0)):
        for _ in range(10):
            env.step(action(env, np.eye(4), world_ee, grip=level))
        a = env.data.qpos[model_qadr(env.model, "right_gripper")]
        b = env.data.qpos[model_qadr(env.model, "right_gripper_b")]
        assert abs(a - opening) < 0.003 and abs(a - b) < 0.001


def test_expert_lifts_a_cube_with_the_feet_out_of_the_work_area(env):
    expert = make_expert(env, np.random.default_rng(0))
    lifted, feet_x = False, []
    feet = [env.model.geom(f"{leg}_foot").id for leg in LEGS[1:]]
    for _ in range(120):
        _, _, _, _, info = env.step(expert.act())
        lifted |= info["lifted"] > 0
        feet_x.append(max(env.data.geom_xpos[g][0] for g in feet))
    assert lifted
    assert max(feet_x) + FOOT_RADIUS < 0.225  # the nearest block face in either variant


def test_standing_feet_rest_on_the_table_top(env):
    mujoco.mj_forward(env.model, env.data)
    for leg in LEGS[1:]:
        foot = env.model.geom(f"{leg}_foot")
        assert abs(env.data.geom_xpos[foot.id][2] - foot.size[0] - TABLE_HEIGHT) < 0.005
