import gymnasium as gym
import mujoco
import numpy as np
import pytest

from lerobot_egox import geometry, layout
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs import scene
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.registration import DEFAULT_EPISODE_STEPS, SIMULATED, gym_id

PAIRS = [(emb, task) for emb, tasks in SIMULATED.items() for task in tasks]


def hold_action(obs: dict) -> np.ndarray:
    """Target = the current EE pose and keypoints: the robot holds still."""
    action = np.zeros(layout.ACTION.size, dtype=np.float32)
    for slot in ("left_ee_pose", "right_ee_pose", "left_ee_keypoints", "right_ee_keypoints", "body_pose"):
        action[layout.ACTION.offsets[slot]] = obs["agent_pos"][layout.STATE.offsets[slot]]
    return action * obs["action_mask"]


@pytest.mark.parametrize("embodiment", list(SIMULATED))
def test_observation_follows_the_egox_layout(embodiment):
    env = gym.make(gym_id(embodiment, SIMULATED[embodiment][0], "id"), image_size=(48, 64))
    obs, info = env.reset(seed=3)
    spec = get_embodiment(embodiment)
    assert obs["pixels"]["main"].shape == (48, 64, 3) and obs["pixels"]["main"].dtype == np.uint8
    assert obs["pixels"]["main"].std() > 5  # a real rendered scene, not a blank frame
    assert obs["agent_pos"].shape == (layout.STATE.size,) and obs["agent_pos"].dtype == np.float32
    np.testing.assert_array_equal(obs["state_mask"], spec.state_mask)
    np.testing.assert_array_equal(obs["action_mask"], spec.action_mask)
    assert obs["embodiment_id"].tolist() == [spec.id]
    assert np.all(obs["agent_pos"][spec.state_mask == 0] == 0)
    raw = env.unwrapped
    slots = layout.STATE.split(obs["agent_pos"])
    np.testing.assert_allclose(slots["body_pose"], geometry.pose9_from_transform(np.eye(4)), atol=1e-6)
    for ee in raw.robot.end_effectors:
        pose = geometry.transform_from_pose9(slots[f"{ee.side}_ee_pose"].astype(np.float64))
        world = raw.world_from_fu() @ pose
        np.testing.assert_allclose(world[:3, 3], raw.data.site(ee.ee_site).xpos, atol=1e-5)
    assert {"is_success", "score"} <= set(info) and info["score"] == 0.0
    assert env.metadata["render_fps"] == layout.FPS
    assert isinstance(raw.task_description, str) and raw.task_description


def test_credits_are_the_info_credits_of_the_last_step_and_average_to_the_score():
    from lerobot_egox.envs.rollout import expert_rollout

    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    with pytest.raises(RuntimeError, match="not been reset"):
        _ = env.credits
    for transition in expert_rollout(env, seed=2, max_steps=80):
        assert env.credits == {name: transition.info[name] for name in ("touched", "lifted", "placed")}
        assert np.mean(list(env.credits.values())) == pytest.approx(transition.info["score"])
    assert env.credits["touched"] > 0, "the expert never touched a block: the comparison pins nothing"


def test_fu_is_gravity_aligned_and_attached_to_the_main_camera():
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    env.reset(seed=0)
    fu = env.world_from_fu()
    np.testing.assert_allclose(fu[:3, 2], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(fu[:3, 3], env.world_from_camera()[:3, 3])
    forward = env.world_from_camera()[:3, :3] @ np.array([0.0, 0.0, -1.0])
    assert forward @ fu[:3, 0] > 0.5  # x points where the camera looks


@pytest.mark.parametrize(("embodiment", "task"), PAIRS)
def test_holding_pose_scores_zero(embodiment, task):
    """A policy that commands the current pose never moves an object: the score stays 0, no success."""
    env = EgoXEnv(embodiment, task, "id", obs_type="agent_pos")
    obs, _ = env.reset(seed=0)
    total = 0.0
    for _ in range(DEFAULT_EPISODE_STEPS[task]):
        obs, reward, terminated, _, info = env.step(hold_action(obs))
        total += reward
        assert not terminated
    assert info["score"] == pytest.approx(0.0) and not info["is_success"]
    assert total == pytest.approx(0.0)


def test_random_actions_do_not_solve_the_task():
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(1)
    start = hold_action(obs)
    for _ in range(150):
        action = start.copy()
        action[layout.ACTION.offsets["right_ee_pose"]][:3] += rng.uniform(-0.15, 0.15, 3)
        obs, _, terminated, _, info = env.step(action * obs["action_mask"])
        assert not terminated
    assert info["score"] < 0.5 and not info["is_success"]


def test_bad_actions_raise_clearly_and_change_nothing():
    env = EgoXEnv("r1lite", "sort", "id", obs_type="agent_pos")
    obs, _ = env.reset(seed=0)
    qpos, ik = env.data.qpos.copy(), env.controller.configuration.q.copy()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    bad = hold_action(obs)
    bad[layout.ACTION.offsets["body_pose"].start] = np.nan
    bad[layout.ACTION.offsets["right_ee_keypoints"].start + 4] = -np.inf
    with pytest.raises(
        ValueError, match=r"2 commanded dimension\(s\) of r1lite: body_pose.x, right_ee_keypoints.kp1.y"
    ):
        env.step(bad)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    np.testing.assert_array_equal(env.controller.configuration.q, ik)


@pytest.mark.parametrize("embodiment", ["xarm7", "z1"])
def test_values_outside_the_action_mask_are_ignored(embodiment):
    """NaN, inf or huge values where the embodiment has no target change nothing, as if they were 0."""
    runs = []
    for fill in (0.0, np.nan, np.inf, -1e300):
        env = EgoXEnv(embodiment, "sort", "id", obs_type="agent_pos")
        obs, _ = env.reset(seed=0)
        action = hold_action(obs).astype(np.float64)
        action[obs["action_mask"] == 0] = fill
        for _ in range(3):
            obs, _, _, _, info = env.step(action)
        assert info["controller_fallbacks"] == 0
        runs.append((env.data.qpos.copy(), obs["agent_pos"]))
    for qpos, state in runs[1:]:
        np.testing.assert_array_equal(qpos, runs[0][0])
        np.testing.assert_array_equal(state, runs[0][1])


def test_step_before_reset_raises():
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    with pytest.raises(gym.error.ResetNeeded, match=r"reset\(\)"):
        env.step(np.zeros(layout.ACTION.size))


def test_info_reports_controller_fallbacks_as_a_scalar():
    """lerobot-eval reads ``is_success``; the fallback count is an extra scalar key, reset with the episode."""
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    _, info = env.reset(seed=0)
    assert info["controller_fallbacks"] == 0
    _, _, _, _, info = env.step(np.zeros(layout.ACTION.size))  # zero 6D columns: the pose target is dropped
    assert info["controller_fallbacks"] == 1 and np.isscalar(info["controller_fallbacks"])
    _, info = env.reset(seed=0)
    assert info["controller_fallbacks"] == 0


def test_reset_is_deterministic_per_seed():
    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    a, _ = env.reset(seed=5)
    qa = env.data.qpos.copy()
    b, _ = env.reset(seed=5)
    np.testing.assert_array_equal(qa, env.data.qpos)
    np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
    env.reset(seed=6)
    assert not np.array_equal(qa, env.data.qpos)


def test_unsimulated_pair_raises(monkeypatch):
    monkeypatch.setitem(SIMULATED, "z1", ("scoop",))  # every simulated embodiment has every task now
    with pytest.raises(ValueError, match="z1/sort is not simulated"):
        EgoXEnv("z1", "sort", "id")


def test_render_is_the_frame_of_the_current_state():
    """The observation's frame and ``render()`` (a video frame in lerobot-eval) are one rendering of each state."""
    env = EgoXEnv("xarm7", "sort", "id", image_size=(32, 32))
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), obs["pixels"]["main"])
    action = hold_action(obs)
    action[layout.ACTION.offsets["right_ee_pose"]][:3] += [0.0, 0.1, 0.1]  # the hand moves in view
    for _ in range(3):
        previous = obs["pixels"]["main"]
        obs, *_ = env.step(action)
        frame = env.render()
        np.testing.assert_array_equal(frame, obs["pixels"]["main"])
        assert not np.array_equal(frame, previous)
    frame[:] = 0  # a caller's copy
    env._renderer.update_scene(env.data, env._camera)
    np.testing.assert_array_equal(env.render(), env._renderer.render())


@pytest.mark.parametrize("embodiment,task", [("xarm7", "sort"), ("g1", "sort")])
def test_fast_render_quality_keeps_the_shadows_of_the_previous_quality(embodiment, task):
    """The env renders without multisampling and with a 256 px shadow map at 96x96, and those frames look like the
    previous quality's (4x multisampling, a 1024 px shadow map): the same shadows, differences only along edges."""
    env = EgoXEnv(embodiment, task, "id", image_size=(96, 96))
    env.reset(seed=3)
    fast = env.render().astype(int)
    assert (env.model.vis.quality.offsamples, env.model.vis.quality.shadowsize) == (0, 256)

    def frame_with(shadow_map_px: int, msaa_samples: int) -> np.ndarray:
        env.model.vis.quality.shadowsize = shadow_map_px
        env.model.vis.quality.offsamples = msaa_samples
        with mujoco.Renderer(env.model, 96, 96) as renderer:
            renderer.update_scene(env.data, env._camera)
            return renderer.render().astype(int)

    previous, shadowless = frame_with(1024, 4), frame_with(0, 4)
    env.close()
    assert np.abs(fast - previous).mean() < 4.0  # levels of 255; measured 1.9 (xarm7) and 3.2 (g1)
    assert np.abs(shadowless - previous).mean() > 3 * np.abs(fast - previous).mean()  # missing shadows show


def test_shadow_map_follows_the_frame_size_within_its_range():
    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    for image_size, shadow_map_px in (((32, 32), 256), ((96, 96), 256), ((480, 640), 1280), ((2000, 1500), 2048)):
        scene.set_render_quality(model, image_size)
        assert model.vis.quality.shadowsize == shadow_map_px
