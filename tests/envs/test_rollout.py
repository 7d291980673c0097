"""The scripted-expert rollout: it ends at the first solved step, or goes on while the expert finishes."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_egox import layout
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.rollout import expert_rollout

SEED = 0  # xArm7 Scoop seed 0: first solved at step 324, the expert's release and lift done 18 steps later
KEYPOINTS = layout.ACTION.offsets["right_ee_keypoints"]


def _hand_opening_cm(action: np.ndarray) -> float:
    """The commanded hand's opening: the fingertip targets' mean distance from their centre, in cm."""
    tips = action[KEYPOINTS].reshape(-1, 3)
    return 100 * float(np.linalg.norm(tips - tips.mean(0), axis=1).mean())


@pytest.fixture(scope="module")
def scoop_env() -> EgoXEnv:
    return EgoXEnv("xarm7", "scoop", "id", obs_type="agent_pos")


def _first_solved(steps) -> int:
    return next(i for i, step in enumerate(steps) if step.terminated)


def test_the_rollout_ends_at_the_first_solved_step_by_default(scoop_env):
    steps = list(expert_rollout(scoop_env, SEED))
    assert _first_solved(steps) == len(steps) - 1


def test_after_success_the_expert_finishes_its_release(scoop_env):
    """Success is read the moment the hand lets go of the scoop: the demo that stops there commands the opening
    for a step or two. With frames after success it records the whole release, stays solved, and stops when the
    expert is done, before the cap."""
    steps = list(expert_rollout(scoop_env, SEED, frames_after_success=30))
    first = _first_solved(steps)
    tail = len(steps) - 1 - first
    assert 0 < tail < 30
    assert all(step.info["is_success"] for step in steps[first:])
    closed = _hand_opening_cm(steps[first - 30].action)  # holding the scoop, on the way to the ledge
    at_success, at_end = _hand_opening_cm(steps[first].action), _hand_opening_cm(steps[-1].action)
    assert at_success < closed + 1.0 < at_end  # opened by more than a centimetre only after the first success


def test_frames_after_success_cap_the_tail(scoop_env):
    steps = list(expert_rollout(scoop_env, SEED, frames_after_success=5))
    assert len(steps) - 1 - _first_solved(steps) == 5
