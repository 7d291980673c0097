"""The R1 Lite model: base and torso, body-pose action, grippers, arm reach over the work area."""

import numpy as np
import pytest

from lerobot_egox import geometry, layout
from lerobot_egox.envs.egox_env import EgoXEnv, model_qadr
from lerobot_egox.envs.experts.base import PALM_DOWN
from lerobot_egox.envs.experts.r1lite import STANCE_X
from lerobot_egox.envs.robots.r1lite import START, TORSO_HOME


@pytest.fixture(scope="module")
def env():
    env = EgoXEnv("r1lite", "sort", "id", obs_type="agent_pos")
    yield env
    env.close()


def qpos(env: EgoXEnv, joint: str) -> float:
    return float(env.data.qpos[model_qadr(env.model, joint)])


def action_for(env: EgoXEnv, world_fu: np.ndarray, ee_world: dict[str, np.ndarray], grip: float) -> np.ndarray:
    """An EgoX action: F_u target ``world_fu``, EE world targets, both grippers at ``grip`` (0 open, 1 closed)."""
    off = layout.ACTION.offsets
    action = np.zeros(layout.ACTION.size, dtype=np.float32)
    action[off["body_pose"]] = geometry.pose9_from_transform(geometry.se3_inverse(env.world_from_fu0) @ world_fu)
    ctrl = env.controller
    for ee in env.robot.end_effectors:
        pose = ee_world.get(ee.side, env.world_from_site(ee.ee_site))
        action[off[f"{ee.side}_ee_pose"]] = geometry.pose9_from_transform(geometry.se3_inverse(world_fu) @ pose)
        opened = ctrl.keypoints(ee, np.array(ee.open_posture))
        closed = ctrl.keypoints(ee, np.array(ee.closed_posture))
        start = off[f"{ee.side}_ee_keypoints"].start
        action[start : start + 6] = ((1 - grip) * opened + grip * closed).reshape(-1)
    return action


def test_body_pose_action_drives_the_base_and_the_camera_rides_level(env):
    env.reset(seed=0)
    target = env.world_from_fu0 @ geometry.se3(geometry.rot_z(0.2), np.array([0.15, -0.1, 0.0]))
    hands = {ee.side: env.world_from_site(ee.ee_site) for ee in env.robot.end_effectors}
    rel = {side: geometry.se3_inverse(env.world_from_fu0) @ pose for side, pose in hands.items()}
    action = action_for(env, target, {side: target @ r for side, r in rel.items()}, grip=0.0)
    for _ in range(40):
        env.step(action)
    fu = env.world_from_fu()
    np.testing.assert_allclose(fu[:3, 3], target[:3, 3], atol=5e-3)
    np.testing.assert_allclose(fu[:3, :3], target[:3, :3], atol=5e-3)
    assert qpos(env, "base_yaw") == pytest.approx(0.2, abs=5e-3)
    for joint, home in TORSO_HOME.items():  # held: the camera only translates and yaws with the base
        assert qpos(env, joint) == pytest.approx(home, abs=5e-3)
    for side, r in rel.items():  # the hands rode along with the body
        np.testing.assert_allclose(env.world_from_site(f"{side}_gripper_site")[:3, 3], (fu @ r)[:3, 3], atol=5e-3)


def test_gripper_fingers_close_together_and_open(env):
    env.reset(seed=0)
    fu = env.world_from_fu()
    for grip, opening in ((1.0, 0.0), (0.0, 0.05)):
        for _ in range(15):
            env.step(action_for(env, fu, {}, grip))
        for side in ("left", "right"):
            lead, follow = qpos(env, f"{side}_gripper"), qpos(env, f"{side}_gripper_b")
            assert lead == pytest.approx(opening, abs=2e-3)
            assert follow == pytest.approx(lead, abs=2e-3)  # finger b mirrors finger a


@pytest.mark.parametrize("side", ["left", "right"])
def test_arms_reach_top_down_poses_over_the_sort_area_from_the_table(env, side):
    env.reset(seed=0)
    fu = env.world_from_fu0.copy()
    fu[0, 3] += STANCE_X - START[0]  # the base drives up to the table, the hands riding along
    hands = {
        ee.side: fu @ geometry.se3_inverse(env.world_from_fu0) @ env.world_from_site(ee.ee_site)
        for ee in env.robot.end_effectors
    }
    for _ in range(30):
        env.step(action_for(env, fu, hands, grip=0.0))
    s = 1.0 if side == "left" else -1.0
    for x, y, z, yaw in ((0.35, 0.05, 0.81, 0.0), (0.45, 0.2, 0.81, 0.7), (0.58, 0.15, 0.88, -0.7)):
        pose = geometry.se3(geometry.rot_z(s * yaw) @ PALM_DOWN, np.array([x, s * y, z]))
        for _ in range(30):
            env.step(action_for(env, fu, hands | {side: pose}, grip=0.0))
        np.testing.assert_allclose(env.world_from_site(f"{side}_gripper_site")[:3, 3], pose[:3, 3], atol=6e-3)
