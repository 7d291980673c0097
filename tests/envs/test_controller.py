import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.envs.egox_env import EgoXEnv


def test_ik_reaches_an_egocentric_pose_target():
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    obs, _ = env.reset(seed=0)
    ee = env.robot.effector("right")
    start = geometry.transform_from_pose9(obs["agent_pos"][layout.STATE.offsets["right_ee_pose"]].astype(float))
    target = start.copy()
    target[:3, 3] += [0.05, -0.04, -0.06]  # in F_u
    action = np.zeros(layout.ACTION.size, dtype=np.float32)
    action[layout.ACTION.offsets["right_ee_pose"]] = geometry.pose9_from_transform(target)
    kp = obs["agent_pos"][layout.STATE.offsets["right_ee_keypoints"]]
    action[layout.ACTION.offsets["right_ee_keypoints"]] = kp
    for _ in range(20):
        obs, *_ = env.step(action)
    reached = env.world_from_fu() @ target
    np.testing.assert_allclose(env.data.site(ee.ee_site).xpos, reached[:3, 3], atol=5e-3)


def test_keypoint_retargeting_recovers_the_finger_posture():
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    env.reset(seed=0)
    ee = env.robot.effector("right")
    ctrl = env.controller
    closed = np.array(ee.closed_posture)
    keypoints = ctrl.keypoints(ee, closed)
    q = np.array(ee.open_posture)
    for _ in range(5):
        q = ctrl.retarget(ee, keypoints, q)
    np.testing.assert_allclose(ctrl.keypoints(ee, q), keypoints, atol=2e-3)
