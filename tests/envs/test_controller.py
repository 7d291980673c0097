import functools

import mink
import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lerobot_egox import geometry, layout
from lerobot_egox.envs.controller import MAX_KEYPOINT, MAX_POSITION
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


# ---- robustness: no finite action breaks the controller ------------------------------------------------------
# Two controllers that differ in every part: xArm7 (one arm, a 16-joint LEAP hand retargeted from four
# fingertips) and R1 Lite (two arms with parallel grippers and a body-pose action driving its mobile base).
ROBUST_EMBODIMENTS = ("xarm7", "r1lite")
HUGE = (1e30, -1e30, 1e300, -1e300, float(np.finfo(np.float32).max), -float(np.finfo(np.float32).max))
ROTATION_FAULTS = ("zeros", "first_zero", "second_zero", "parallel", "anti_parallel", "tiny", "huge")


@functools.cache
def robust_env(embodiment: str) -> EgoXEnv:
    return EgoXEnv(embodiment, "sort", "id", obs_type="agent_pos")


def commanded_slots(env: EgoXEnv, kind: str) -> list[str]:
    return [name for name in env.robot.spec.slot_sizes(layout.ACTION_KEY) if layout.ACTION.slot(name).kind == kind]


def hold_action(obs: dict) -> np.ndarray:
    """Targets = the current state: a valid action that holds the robot still."""
    action = np.zeros(layout.ACTION.size)
    for slot in layout.ACTION.slots:
        action[layout.ACTION.offsets[slot.name]] = obs["agent_pos"][layout.STATE.offsets[slot.name]]
    return action * obs["action_mask"]


def broken_rotation(fault: str, column: np.ndarray) -> np.ndarray:
    other = np.cross(column, [0.3, -0.5, 0.8])
    return {
        "zeros": np.zeros(6),
        "first_zero": np.concatenate([np.zeros(3), column]),
        "second_zero": np.concatenate([column, np.zeros(3)]),
        "parallel": np.concatenate([column, 3.0 * column]),
        "anti_parallel": np.concatenate([column, -column]),
        "tiny": np.concatenate([column, other]) * 1e-300,
        "huge": np.concatenate([column, other]) * 1e300,
    }[fault]


@st.composite
def garbage(draw: st.DrawFn, env: EgoXEnv, valid: np.ndarray) -> np.ndarray:
    """One degenerate but finite action, derived from the valid action ``valid``."""
    action = valid.copy()
    kind = draw(st.sampled_from(["all_zero", "rotation", "position", "keypoints", "everything", "wild_in_bounds"]))
    poses, keypoints = commanded_slots(env, "pose"), commanded_slots(env, "keypoints")
    huge_or_wild = st.one_of(st.sampled_from(HUGE), st.floats(-1e6, 1e6, allow_nan=False))
    if kind == "all_zero":
        action[:] = 0.0
    elif kind == "rotation":
        offsets = layout.ACTION.offsets[draw(st.sampled_from(poses))]
        column = draw(arrays(np.float64, 3, elements=st.floats(-2, 2)).filter(lambda v: np.linalg.norm(v) > 0.1))
        action[offsets.start + 3 : offsets.stop] = broken_rotation(draw(st.sampled_from(ROTATION_FAULTS)), column)
    elif kind == "position":
        offsets = layout.ACTION.offsets[draw(st.sampled_from(poses))]
        action[offsets.start : offsets.start + 3] = draw(arrays(np.float64, 3, elements=huge_or_wild))
    elif kind == "keypoints":
        offsets = layout.ACTION.offsets[draw(st.sampled_from(keypoints))]
        action[offsets] = draw(arrays(np.float64, offsets.stop - offsets.start, elements=huge_or_wild))
    elif kind == "everything":
        action[:] = draw(arrays(np.float64, layout.ACTION.size, elements=huge_or_wild))
    else:  # every target somewhere inside the bounds: followed, however wild
        for name in poses:
            offsets = layout.ACTION.offsets[name]
            action[offsets] = draw(arrays(np.float64, 9, elements=st.floats(-MAX_POSITION, MAX_POSITION)))
        for name in keypoints:
            offsets = layout.ACTION.offsets[name]
            size = offsets.stop - offsets.start
            action[offsets] = draw(arrays(np.float64, size, elements=st.floats(-MAX_KEYPOINT, MAX_KEYPOINT)))
    return action * env.robot.spec.action_mask


def assert_unbroken(env: EgoXEnv, obs: dict) -> None:
    """IK state, set-points, simulation state and observation finite, and MuJoCo raised no warning."""
    assert np.all(np.isfinite(env.controller.configuration.q)), "IK configuration is not finite"
    assert np.all(np.isfinite(env.data.ctrl)), "actuator set-points are not finite"
    assert np.all(np.isfinite(env.data.qpos)) and np.all(np.isfinite(env.data.qvel))
    assert np.all(np.isfinite(obs["agent_pos"])), "observation is not finite"
    warnings = {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(env.data.warning) if w.number}
    assert not warnings, f"MuJoCo warnings: {warnings}"


@pytest.mark.parametrize("embodiment", ROBUST_EMBODIMENTS)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_degenerate_actions_never_break_the_controller(embodiment, data):
    """Alternating garbage and valid actions keep everything finite and MuJoCo silent."""
    env = robust_env(embodiment)
    obs, _ = env.reset(seed=0)
    valid = hold_action(obs)
    for _ in range(data.draw(st.integers(1, 4), label="rounds")):
        for _ in range(data.draw(st.integers(1, 3), label="garbage steps")):
            obs, *_ = env.step(data.draw(garbage(env, valid), label="garbage"))
            assert_unbroken(env, obs)
        obs, *_ = env.step(valid)
        assert_unbroken(env, obs)


def every_kind_of_garbage(env: EgoXEnv, valid: np.ndarray) -> list[np.ndarray]:
    """A fixed sequence of each degenerate action kind, on every commanded slot."""
    actions = [np.zeros(layout.ACTION.size)]
    column = np.array([0.2, -0.7, 0.4])
    for name in commanded_slots(env, "pose"):
        offsets = layout.ACTION.offsets[name]
        for fault in ROTATION_FAULTS:
            actions.append(valid.copy())
            actions[-1][offsets.start + 3 : offsets.stop] = broken_rotation(fault, column)
        for value in HUGE:
            actions.append(valid.copy())
            actions[-1][offsets.start : offsets.start + 3] = value
    for name in commanded_slots(env, "keypoints"):
        for value in HUGE:
            actions.append(valid.copy())
            actions[-1][layout.ACTION.offsets[name]] = value
    return [a * env.robot.spec.action_mask for a in actions]


@pytest.mark.parametrize("embodiment", ROBUST_EMBODIMENTS)
def test_a_valid_action_after_garbage_still_tracks_its_target(embodiment):
    env = robust_env(embodiment)
    obs, _ = env.reset(seed=0)
    valid = hold_action(obs)
    for action in every_kind_of_garbage(env, valid):
        obs, *_ = env.step(action)
        assert_unbroken(env, obs)
    ee = env.robot.end_effectors[-1]
    name = f"{ee.side}_ee_pose"
    start = geometry.transform_from_pose9(valid[layout.ACTION.offsets[name]])
    target = start.copy()
    target[:3, 3] += [0.04, 0.03, -0.05]  # in F_u
    action = valid.copy()
    action[layout.ACTION.offsets[name]] = geometry.pose9_from_transform(target)
    for _ in range(25):
        obs, *_ = env.step(action)
    assert_unbroken(env, obs)
    reached = geometry.transform_from_pose9(obs["agent_pos"][layout.STATE.offsets[name]].astype(np.float64))
    np.testing.assert_allclose(reached[:3, 3], target[:3, 3], atol=5e-3)
    assert geometry.rotation_error(reached[:3, :3].T @ target[:3, :3]) < 0.05


def test_targets_beyond_the_bounds_are_dropped_and_counted():
    env = robust_env("xarm7")
    obs, info = env.reset(seed=0)
    assert info["controller_fallbacks"] == 0
    valid = hold_action(obs)
    pose, keypoints = layout.ACTION.offsets["right_ee_pose"], layout.ACTION.offsets["right_ee_keypoints"]
    inside = valid.copy()
    inside[pose.start : pose.start + 3] = [MAX_POSITION, -MAX_POSITION, 0.3]
    inside[keypoints.start : keypoints.start + 12] = -MAX_KEYPOINT
    assert not env.controller.sanitise(inside).dropped
    beyond = valid.copy()
    beyond[pose.start] = np.nextafter(MAX_POSITION, np.inf)
    beyond[keypoints.start + 11] = -np.nextafter(MAX_KEYPOINT, np.inf)
    assert env.controller.sanitise(beyond).dropped == {"right_ee_pose", "right_ee_keypoints"}
    target = env.controller.frame_tasks["right"].transform_target_to_world.as_matrix()
    hand = env.controller.targets[env.controller.joint_index(env.robot.effector("right").ee_joints)]
    _, _, _, _, info = env.step(beyond)
    assert info["controller_fallbacks"] == 2
    np.testing.assert_array_equal(env.controller.frame_tasks["right"].transform_target_to_world.as_matrix(), target)
    np.testing.assert_array_equal(
        env.controller.targets[env.controller.joint_index(env.robot.effector("right").ee_joints)], hand
    )
    # a value in a slot outside the action mask is no target at all: neither dropped nor counted
    masked = valid.copy()
    masked[layout.ACTION.offsets["left_ee_pose"]] = 1e30
    masked[keypoints.start + 12 : keypoints.stop] = 1e30  # a fifth keypoint, which the four-finger hand lacks
    assert not env.controller.sanitise(masked).dropped


@pytest.mark.parametrize("fault", ROTATION_FAULTS)
@pytest.mark.parametrize("embodiment", ROBUST_EMBODIMENTS)
def test_a_degenerate_rotation_keeps_the_last_valid_target(embodiment, fault):
    """Right after a reset the last valid targets are where the end effectors and the body are; later, the last
    valid action's."""
    env = robust_env(embodiment)
    obs, _ = env.reset(seed=0)
    ctrl = env.controller
    tasks = {ee.ee_site: ctrl.frame_tasks[ee.side] for ee in env.robot.end_effectors}
    if ctrl.body_task is not None:
        tasks[env.robot.body_frame] = ctrl.body_task
    broken = hold_action(obs)
    for name in commanded_slots(env, "pose"):
        broken[layout.ACTION.offsets[name]][3:] = broken_rotation(fault, np.array([0.2, -0.7, 0.4]))
    at_reset = {frame: task.transform_target_to_world.as_matrix() for frame, task in tasks.items()}
    for frame, target in at_reset.items():
        kind = "body" if frame == env.robot.body_frame else "site"
        np.testing.assert_allclose(ctrl.configuration.get_transform_frame_to_world(frame, kind).as_matrix(), target)
    _, _, _, _, info = env.step(broken)
    for frame, task in tasks.items():
        np.testing.assert_array_equal(task.transform_target_to_world.as_matrix(), at_reset[frame])
    assert info["controller_fallbacks"] == len(commanded_slots(env, "pose"))
    valid = hold_action(obs)
    valid[layout.ACTION.offsets[f"{env.robot.end_effectors[-1].side}_ee_pose"]][:3] += [0.03, 0.0, 0.02]
    env.step(valid)
    after_valid = {frame: task.transform_target_to_world.as_matrix() for frame, task in tasks.items()}
    _, _, _, _, info = env.step(broken)
    for frame, task in tasks.items():
        np.testing.assert_array_equal(task.transform_target_to_world.as_matrix(), after_valid[frame])
    assert info["controller_fallbacks"] == 2 * len(commanded_slots(env, "pose"))


@pytest.mark.parametrize("unsolvable", [1e30, np.nan], ids=["no_qp_solution", "non_finite_solution"])
def test_a_failed_ik_solve_leaves_the_configuration_as_it_was(unsolvable):
    """The sanitising step keeps such targets out; the solve itself is the last guard."""
    env = robust_env("xarm7")
    env.reset(seed=0)
    ctrl = env.controller
    start = ctrl.configuration.q.copy()
    target = np.eye(4)
    target[:3, 3] = unsolvable
    ctrl.frame_tasks["right"].set_target(mink.SE3.from_matrix(target))
    with np.errstate(all="ignore"):
        assert not ctrl._solve_ik([ctrl.posture, ctrl.frame_tasks["right"]])
    np.testing.assert_array_equal(ctrl.configuration.q, start)
