"""The simulated human: head egomotion, free-floating wrists, five-finger hands with coupled distal joints."""

import mujoco
import numpy as np
import pytest

from lerobot_egox import geometry, layout
from lerobot_egox.envs.egox_env import EgoXEnv, model_qadr
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.robots import human_hand


@pytest.fixture(scope="module")
def env():
    env = EgoXEnv("human", "sort", "id", obs_type="agent_pos")
    yield env
    env.close()


def hold(env: EgoXEnv, obs: dict) -> np.ndarray:
    """An action whose targets are the current body pose, EE poses and keypoints."""
    action = np.zeros(layout.ACTION.size, dtype=np.float32)
    for slot in ("body_pose", "left_ee_pose", "right_ee_pose", "left_ee_keypoints", "right_ee_keypoints"):
        action[layout.ACTION.offsets[slot]] = obs["agent_pos"][layout.STATE.offsets[slot]]
    return action * obs["action_mask"]


def qpos(env: EgoXEnv, joint: str) -> float:
    return float(env.data.qpos[model_qadr(env.model, joint)])


def test_the_state_holds_no_hand_or_head_joints(env):
    obs, _ = env.reset(seed=0)
    state = obs["agent_pos"]
    assert not state[layout.STATE.offsets["robot_joints"]].any() and not state[layout.STATE.offsets["ee_joints"]].any()
    keypoints = state[layout.STATE.offsets["right_ee_keypoints"]][:15].reshape(5, 3)
    assert np.all(keypoints[1:, 0] > 0.05) and keypoints[0, 0] < -0.03  # fingers ahead of the palm, thumb behind


def test_body_pose_action_moves_the_head_to_its_target(env):
    obs, _ = env.reset(seed=0)
    action = hold(env, obs)
    target = geometry.se3(geometry.rot_z(0.3), np.array([0.06, -0.04, -0.03]))
    action[layout.ACTION.offsets["body_pose"]] = geometry.pose9_from_transform(target)
    palm = env.data.site("right_palm_site").xpos.copy()
    for _ in range(25):
        obs, *_ = env.step(action)
    reached = geometry.se3_inverse(env.world_from_fu0) @ env.world_from_fu()
    np.testing.assert_allclose(reached[:3, 3], target[:3, 3], atol=3e-3)
    assert abs(np.arctan2(reached[1, 0], reached[0, 0]) - 0.3) < 0.01
    # EE targets are in the current F_u: the start EE poses, commanded in the moving F_u, go along with the head.
    np.testing.assert_allclose(
        env.data.site("right_palm_site").xpos,
        target[:3, :3] @ (palm - env.world_from_fu0[:3, 3]) + env.world_from_fu0[:3, 3] + target[:3, 3],
        atol=5e-3,
    )


@pytest.mark.parametrize("side", ["left", "right"])
def test_wrist_ik_reaches_poses_across_the_work_area(env, side):
    obs, _ = env.reset(seed=0)
    fu0_inv = geometry.se3_inverse(env.world_from_fu0)
    rng = np.random.default_rng(1 if side == "left" else 2)
    for _ in range(4):
        pos = np.array([rng.uniform(0.25, 0.6), rng.uniform(-0.25, 0.25), TABLE_HEIGHT + rng.uniform(0.1, 0.3)])
        rot = geometry.rot_z(rng.uniform(-np.pi / 2, np.pi / 2)) @ geometry.rot_y(rng.uniform(-0.6, 0.6))
        rot = rot @ np.diag([1.0, -1.0, -1.0])  # palm down
        action = hold(env, obs)
        action[layout.ACTION.offsets[f"{side}_ee_pose"]] = geometry.pose9_from_transform(
            fu0_inv @ geometry.se3(rot, pos)
        )
        for _ in range(40):
            obs, *_ = env.step(action)
        site = env.data.site(f"{side}_palm_site")
        assert np.linalg.norm(site.xpos - pos) < 5e-3
        assert np.linalg.norm(geometry.rotation_error(site.xmat.reshape(3, 3).T @ rot)) < 0.02


@pytest.mark.parametrize("side", ["left", "right"])
def test_keypoint_blends_retarget_along_a_smooth_path(env, side):
    """The experts blend open and closed fingertip positions: retargeting must follow the blend both ways."""
    env.reset(seed=0)
    ctrl, ee = env.controller, env.robot.effector(side)
    opened, closed = np.array(ee.open_posture), np.array(ee.closed_posture)
    ko, kc = ctrl.keypoints(ee, opened), ctrl.keypoints(ee, closed)
    for start, end, q in ((ko, kc, opened), (kc, ko, closed)):
        for a in np.linspace(0.1, 1.0, 10):
            target = (1 - a) * start + a * end
            q = ctrl.retarget(ee, target, q)
            assert np.abs(ctrl.keypoints(ee, q) - target).max() < 2e-3


def test_closing_the_hand_moves_the_coupled_distal_joints(env):
    obs, _ = env.reset(seed=0)
    action = hold(env, obs)
    ee = env.robot.effector("right")
    closed = env.controller.keypoints(ee, np.array(ee.closed_posture))
    action[layout.ACTION.offsets["right_ee_keypoints"]][: closed.size] = closed.reshape(-1)
    for _ in range(20):
        env.step(action)
    for finger in human_hand.FINGERS:
        pip, dip = qpos(env, f"right_{finger}_pip"), qpos(env, f"right_{finger}_dip")
        assert pip > 0.3 and dip == pytest.approx(human_hand.DIP_RATIO * pip, abs=0.02)
    tips = np.stack([env.data.site(s).xpos for s in ee.keypoint_sites])
    assert np.linalg.norm(tips[0] - tips[2]) < 0.04  # thumb and middle fingertips meet below the palm


def test_hands_do_not_collide_with_each_other_but_touch_objects(env):
    env.reset(seed=0)
    hand = [g for g in range(env.model.ngeom) if env.model.body(env.model.geom_bodyid[g]).name.startswith("right_")]
    other = [g for g in range(env.model.ngeom) if env.model.body(env.model.geom_bodyid[g]).name.startswith("left_")]
    table = env.model.geom("table").id

    def collides(a: int, b: int) -> bool:
        m = env.model
        return bool(m.geom_contype[a] & m.geom_conaffinity[b] or m.geom_contype[b] & m.geom_conaffinity[a])

    assert hand and other and not any(collides(a, b) for a in hand for b in other)
    assert all(collides(a, table) for a in hand)
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, "main") >= 0
