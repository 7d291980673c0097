"""The rollout view: a checkpoint run in the EgoX env as lerobot-eval runs it; its recording read back from the .rrd."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from rrd_testing import read_rrd

from lerobot_egox import geometry, layout
from lerobot_egox.rollout_view import (
    Rollout,
    dream_cosines,
    predicted_ee_positions,
    record_rollout,
    replay_credits,
    run_rollout,
)

EMBODIMENT, TASK, VARIANT, SEED = "xarm7", "sort", "ood", 3
STEPS = 10
CHUNK_SIZE, ACTION_STEPS, DREAM_OFFSETS = 8, 4, (2, 4)  # those of the mxt_plus_checkpoint fixture


@pytest.fixture(scope="module")
def rollout(mxt_plus_checkpoint: Path) -> Rollout:
    return run_rollout(mxt_plus_checkpoint, EMBODIMENT, TASK, VARIANT, seed=SEED, episode_length=STEPS)


@pytest.fixture(scope="module")
def recording(rollout: Rollout, tmp_path_factory: pytest.TempPathFactory) -> dict:
    rrd = tmp_path_factory.mktemp("rollout") / "rollout.rrd"
    record_rollout(rollout, save=rrd)
    return read_rrd(rrd)


def _positions(state: np.ndarray, side: str) -> np.ndarray:
    """The EE position of an EgoX state in F_u at the first frame."""
    body = geometry.transform_from_pose9(state[layout.STATE.offsets["body_pose"]])
    return geometry.transform_points(body, state[layout.STATE.offsets[f"{side}_ee_pose"]][None, :3])[0]


def test_the_rollout_is_what_the_env_did_with_the_executed_chunks(rollout: Rollout):
    """Replaying the recorded actions in a fresh env from the same seed gives the recorded frames, success and score;
    the actions are the first steps of the chunks predicted at the frames where select_action refilled its queue."""
    from lerobot_egox.envs.egox_env import EgoXEnv

    assert rollout.actions.shape == (STEPS, layout.ACTION.size)
    assert rollout.chunks.shape == (STEPS, CHUNK_SIZE, layout.ACTION.size)
    env = EgoXEnv(EMBODIMENT, TASK, VARIANT, image_size=rollout.images.shape[1:3])
    observation, _ = env.reset(seed=SEED)
    for t, action in enumerate(rollout.actions):
        np.testing.assert_array_equal(observation["agent_pos"], rollout.states[t])
        np.testing.assert_array_equal(observation["pixels"]["main"], rollout.images[t])
        np.testing.assert_array_equal(observation["action_mask"], rollout.action_masks[t])
        refill = t - t % ACTION_STEPS
        np.testing.assert_allclose(action, rollout.chunks[refill, t - refill], atol=1e-6)
        observation, _, _, _, info = env.step(action)
        assert info["is_success"] == rollout.successes[t]
        assert info["score"] == pytest.approx(rollout.scores[t])
    env.close()
    assert rollout.instruction == env.task_description
    assert not np.array_equal(rollout.states[0], rollout.states[-1]), "the arm never moved: the replay pins nothing"


def test_recording_has_the_rollout_entities_and_values(rollout: Rollout, recording: dict):
    for entity in (
        "/camera/main",
        "/world",
        "/world/body/right_ee",
        "/world/body/targets/right_ee",
        "/world/executed/right_ee",
        "/world/predicted/right_ee",
        "/masks/state/right_ee_pose",
        "/masks/action/right_ee_keypoints",
        "/policy",
        "/policy/action_chunk",
        "/outcome/success",
        "/outcome/score",
        "/outcome/reward",
        "/outcome/credits/touched",
        "/outcome/credits/lifted",
        "/outcome/credits/placed",
        "/task",
        "/embodiment",
    ):
        assert entity in recording, f"{entity} missing from the recording"
    assert "/world/predicted/left_ee" not in recording, "xarm7 has no left arm"
    assert sorted(recording["/camera/main"]["Image:buffer"]) == list(range(STEPS))
    chunks = recording["/policy/action_chunk"]["Tensor:data"]
    predicted = recording["/world/predicted/right_ee"]["LineStrips3D:strips"]
    executed = recording["/world/executed/right_ee"]["LineStrips3D:strips"]
    for t in range(STEPS):
        assert chunks[t][0]["shape"] == [CHUNK_SIZE, layout.ACTION.size]
        np.testing.assert_allclose(np.reshape(chunks[t][0]["buffer"], (CHUNK_SIZE, -1)), rollout.chunks[t], atol=1e-6)
        body = geometry.transform_from_pose9(rollout.states[t][layout.STATE.offsets["body_pose"]])
        expected = predicted_ee_positions(rollout.chunks[t], "right", body)
        assert len(predicted[t][0]) == CHUNK_SIZE
        np.testing.assert_allclose(predicted[t][0], expected, atol=1e-6)
        path = [_positions(rollout.states[s], "right") for s in range(t + 1)]
        np.testing.assert_allclose(executed[t][0], path, atol=1e-6)
        assert recording["/outcome/success"]["Scalars:scalars"][t] == [float(rollout.successes[t])]
        assert recording["/outcome/score"]["Scalars:scalars"][t][0] == pytest.approx(rollout.scores[t])
        for name, values in rollout.credits.items():
            assert recording[f"/outcome/credits/{name}"]["Scalars:scalars"][t] == [pytest.approx(values[t])]
        assert recording["/masks/action/right_ee_pose"]["Scalars:scalars"][t] == [1.0]
    assert recording["/policy"]["TextLog:text"][None][0].startswith("mxt_plus from ")


def test_the_rollout_has_the_tasks_credits_after_each_action(rollout: Rollout):
    """Sort's three credits, one value per executed action; the score after each action is their mean."""
    assert list(rollout.credits) == ["touched", "lifted", "placed"]
    for values in rollout.credits.values():
        assert values.shape == (STEPS,)
    np.testing.assert_allclose(np.mean(list(rollout.credits.values()), axis=0), rollout.scores, atol=1e-9)
    assert "(touched " in rollout.summary()


def test_replayed_credits_are_those_the_env_gave_after_each_expert_action():
    """An expert's actions replayed: every step's credits as the env gave them live, credits that change along the
    episode (so a replay one step off would differ)."""
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.rollout import expert_rollout

    env = EgoXEnv("xarm7", "scoop", "id", obs_type="agent_pos")
    seed, steps = 5, 140
    live = list(expert_rollout(env, seed, max_steps=steps))
    actions = np.stack([transition.action for transition in live])
    scores = np.array([transition.info["score"] for transition in live])
    credits = replay_credits("xarm7", "scoop", "id", seed, actions, scores)
    assert list(credits) == ["grasped", "collected", "in_bin", "returned"]
    for name, values in credits.items():
        np.testing.assert_array_equal(values, [transition.info[name] for transition in live], err_msg=name)
    changes = np.flatnonzero(np.diff(credits["grasped"]))
    assert len(changes) == 1 and 0 < changes[0] < steps - 2, "the scoop must be grasped inside the replayed steps"


def test_a_replay_that_does_not_reproduce_the_rollouts_scores_is_refused():
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.rollout import expert_rollout

    env = EgoXEnv("xarm7", "scoop", "id", obs_type="agent_pos")
    live = list(expert_rollout(env, 5, max_steps=60))
    actions = np.stack([transition.action for transition in live])
    scores = np.array([transition.info["score"] for transition in live])
    scores[40:] += 0.25
    with pytest.raises(RuntimeError, match=r"seed 5: replaying the rollout's actions gave score .* after step 40 "):
        replay_credits("xarm7", "scoop", "id", 5, actions, scores)


def test_success_and_score_are_on_the_timeline(rollout: Rollout, tmp_path: Path):
    """A rollout that succeeds at its last step, with score increments along the way."""
    rewards = np.linspace(0.0, 0.2, STEPS)
    successes = np.arange(STEPS) == STEPS - 1
    succeeded = dataclasses.replace(rollout, rewards=rewards, successes=successes)
    record_rollout(succeeded, save=tmp_path / "success.rrd")
    recording = read_rrd(tmp_path / "success.rrd")
    logged = recording["/outcome/success"]["Scalars:scalars"]
    assert [logged[t][0] for t in range(STEPS)] == [float(s) for s in successes]
    score = recording["/outcome/score"]["Scalars:scalars"]
    np.testing.assert_allclose([score[t][0] for t in range(STEPS)], np.cumsum(rewards))
    assert succeeded.success and "success, score 1.000" in succeeded.summary()


def test_executed_path_is_placed_with_each_frames_body_pose(rollout: Rollout, tmp_path: Path):
    """A body that moves (F_u relative to the first frame) carries the executed EE positions along."""
    states = rollout.states.copy()
    body = layout.STATE.offsets["body_pose"]
    for t in range(STEPS):
        states[t, body] = geometry.pose9_from_transform(geometry.se3(geometry.rot_z(0.1 * t), [0.05 * t, 0.0, 0.0]))
    moved = dataclasses.replace(rollout, states=states)
    record_rollout(moved, save=tmp_path / "moved.rrd")
    executed = read_rrd(tmp_path / "moved.rrd")["/world/executed/right_ee"]["LineStrips3D:strips"]
    ee = layout.STATE.offsets["right_ee_pose"]
    for t in range(STEPS):
        world_from_body = geometry.transform_from_pose9(states[t, body])
        np.testing.assert_allclose(
            executed[STEPS - 1][0][t], world_from_body[:3, :3] @ states[t, ee][:3] + world_from_body[:3, 3], atol=1e-6
        )


def test_dream_similarity_is_logged_per_offset_once_the_dreamed_frame_arrives(rollout: Rollout, recording: dict):
    assert rollout.dream_offsets == DREAM_OFFSETS
    for j, k in enumerate(DREAM_OFFSETS):
        logged = recording[f"/dreaming/cosine/offset_{k}"]["Scalars:scalars"]
        assert sorted(logged) == list(range(k, STEPS)), "a dream is compared when the frame it dreamed of arrives"
        np.testing.assert_allclose([logged[t][0] for t in range(k, STEPS)], rollout.dream_cosines[k:, j], atol=1e-6)
        assert np.isfinite(rollout.dream_cosines[k:, j]).all() and np.isnan(rollout.dream_cosines[:k, j]).all()


def test_dream_cosines_compare_the_dream_of_frame_t_minus_k_with_the_target_of_frame_t():
    rng = np.random.default_rng(0)
    targets = rng.normal(size=(9, 16))
    offsets = (1, 3)
    dreams = np.zeros((9, len(offsets), 16))
    for j, k in enumerate(offsets):
        dreams[: 9 - k, j] = 2.0 * targets[k:]  # a perfect dream (cosine ignores the scale)
        dreams[9 - k :, j] = rng.normal(size=(k, 16))  # dreams past the last frame are never compared
    cosines = dream_cosines(dreams, targets, offsets)
    for j, k in enumerate(offsets):
        assert np.isnan(cosines[:k, j]).all()
        np.testing.assert_allclose(cosines[k:, j], 1.0)


def _chunk(body_positions: np.ndarray, ee_position: np.ndarray) -> np.ndarray:
    """A chunk of body pose targets at ``body_positions`` (n, 3), unrotated, and a fixed right EE target in F_u."""
    chunk = np.zeros((len(body_positions), layout.ACTION.size))
    offsets = layout.ACTION.offsets
    chunk[:, offsets["body_pose"]] = geometry.pose9_from_transform(geometry.se3(np.eye(3), body_positions))
    chunk[:, offsets["right_ee_pose"]] = geometry.pose9_from_transform(geometry.se3(np.eye(3), ee_position))
    return chunk


def test_predicted_chunks_follow_the_predicted_body_motion_from_the_current_body_pose():
    now = geometry.se3(geometry.rot_z(np.pi / 2), [1.0, 0.0, 0.0])  # the current F_u in world
    ee = np.array([0.3, 0.0, 0.1])
    # A body that moves 0.1 m forward per step from wherever the policy believes it starts: the EE follows.
    moving = _chunk(np.array([[0.5 + 0.1 * s, 2.0, 0.0] for s in range(4)]), ee)
    expected = [geometry.transform_points(now, (ee + np.array([0.1 * s, 0.0, 0.0]))[None])[0] for s in range(4)]
    np.testing.assert_allclose(predicted_ee_positions(moving, "right", now), expected, atol=1e-12)
    # A fixed body predicted at a wrong absolute pose is drawn from where the body is.
    still = _chunk(np.full((4, 3), 5.0), ee)
    np.testing.assert_allclose(predicted_ee_positions(still, "right", now), [[1.0, 0.3, 0.1]] * 4, atol=1e-12)
    # An unusable body pose target (a degenerate rotation) keeps the current F_u at that step.
    rot6d = layout.ACTION.offsets["body_pose"].start + 3
    moving[2, rot6d : rot6d + 6] = 0.0
    np.testing.assert_allclose(predicted_ee_positions(moving, "right", now)[2], [1.0, 0.3, 0.1], atol=1e-12)
