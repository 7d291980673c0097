"""The Unitree G1 model: couplings, hands, held waist, reach of both arms, camera view."""

import mujoco
import numpy as np
import pytest

from lerobot_egox import geometry, layout
from lerobot_egox.envs.egox_env import EgoXEnv, model_qadr
from lerobot_egox.envs.experts.base import PALM_DOWN
from lerobot_egox.envs.registration import simulated_embodiment
from lerobot_egox.envs.robots import g1, inspire_hand
from lerobot_egox.envs.scene import model_xml


@pytest.fixture(scope="module")
def env():
    env = EgoXEnv("g1", "sort", "id", obs_type="agent_pos")
    env.reset(seed=0)
    yield env
    env.close()


def hold_with(env: EgoXEnv, obs: dict, side: str, keypoints: np.ndarray | None = None, move=(0.0, 0.0, 0.0)):
    """The action that keeps every EE where it is, with ``side``'s keypoints and position (in F_u) changed."""
    action = np.zeros(layout.ACTION.size, dtype=np.float32)
    state = obs["agent_pos"]
    for s in ("left", "right"):
        pose = state[layout.STATE.offsets[f"{s}_ee_pose"]].copy()
        kp = state[layout.STATE.offsets[f"{s}_ee_keypoints"]].copy()
        if s == side:
            pose[:3] += move
            if keypoints is not None:
                kp[: keypoints.size] = keypoints.reshape(-1)
        action[layout.ACTION.offsets[f"{s}_ee_pose"]] = pose
        action[layout.ACTION.offsets[f"{s}_ee_keypoints"]] = kp
    return action


def test_model_uses_the_spec_names_and_real_arm_ranges():
    robot = simulated_embodiment("g1").robot
    model = mujoco.MjModel.from_xml_string(model_xml(robot))
    for joint in (*robot.spec.joint_names, *robot.spec.ee_joint_names):
        assert model.actuator(joint).trnid[0] == model.joint(joint).id
    np.testing.assert_allclose(model.joint("left_shoulder_roll").range, (-1.588, 2.252))
    np.testing.assert_allclose(model.joint("right_shoulder_roll").range, (-2.252, 1.588))
    np.testing.assert_allclose(model.joint("left_elbow").range, (-1.047, 2.094))
    assert robot.held_joints == ("waist_yaw", "waist_roll", "waist_pitch")
    assert [ee.keypoint_sites[0] for ee in robot.end_effectors] == ["left_thumb_tip", "right_thumb_tip"]


def test_coupled_joints_follow_their_leaders(env):
    obs, _ = env.reset(seed=0)
    ee = env.robot.effector("right")
    closed = env.controller.keypoints(ee, np.array(ee.closed_posture))
    action = hold_with(env, obs, "right", closed)
    for _ in range(15):
        obs, *_ = env.step(action)
    q = env.data.qpos
    for follower, leader, ratio, offset in ee.coupled:
        expected = offset + ratio * q[model_qadr(env.model, leader)]
        assert abs(q[model_qadr(env.model, follower)] - expected) < 0.02, follower
    assert q[model_qadr(env.model, "right_index")] > 1.2  # the hand did close


def test_closed_hand_squeezes_with_bounded_force(env):
    model = env.model
    for side in ("left", "right"):
        for joint in inspire_hand.joint_names(side):
            lo, hi = model.actuator(joint).forcerange
            assert model.actuator(joint).forcelimited and 0 < hi <= 20 and lo == -hi


def test_waist_is_held_and_the_camera_stays_still(env):
    obs, _ = env.reset(seed=0)
    camera = env.world_from_camera().copy()
    action = hold_with(env, obs, "right", move=(0.1, 0.05, -0.1))
    for _ in range(20):
        obs, *_ = env.step(action)
    np.testing.assert_allclose(env.data.qpos[model_qadr(env.model, "waist_pitch")], g1.LEAN, atol=0.01)
    np.testing.assert_allclose(env.world_from_camera(), camera, atol=5e-3)


@pytest.mark.parametrize(
    ("side", "target"),
    [
        ("right", (0.28, -0.15, 0.83)),  # a near block, grasp height
        ("right", (0.46, -0.2, 0.83)),  # a far block
        ("right", (0.58, -0.225, 0.93)),  # over the outer container
        ("left", (0.46, 0.1, 0.83)),
        ("left", (0.58, 0.075, 0.93)),
    ],
)
def test_ik_reaches_the_work_area_palm_down(env, side, target):
    obs, _ = env.reset(seed=0)
    shoulder = env.data.body(f"{side}_shoulder_pitch_link").xpos
    yaw = float(np.arctan2(target[1] - shoulder[1], target[0] - shoulder[0]))
    world_target = geometry.se3(geometry.rot_z(yaw) @ PALM_DOWN, np.array(target))
    action = hold_with(env, obs, side)
    action[layout.ACTION.offsets[f"{side}_ee_pose"]] = geometry.pose9_from_transform(
        geometry.se3_inverse(env.world_from_fu()) @ world_target
    )
    for _ in range(40):
        env.step(action)
    np.testing.assert_allclose(env.data.site(f"{side}_palm_site").xpos, target, atol=0.01)


def test_main_camera_sees_the_work_area(env):
    env.reset(seed=0)
    camera = env.world_from_camera()
    fovy = np.radians(env.model.cam_fovy[env.model.camera("main").id])
    for point in ((0.25, -0.2, 0.75), (0.46, 0.2, 0.75), (0.6, -0.25, 0.75), (0.6, 0.25, 0.75)):
        local = geometry.se3_inverse(camera)[:3, :3] @ (np.array(point) - camera[:3, 3])
        assert local[2] < 0  # in front (MuJoCo cameras look along -z)
        assert abs(np.arctan2(local[1], -local[2])) < fovy / 2 and abs(np.arctan2(local[0], -local[2])) < fovy / 2
