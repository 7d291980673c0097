"""Retargeting human fingertips onto robot hands: synthetic hands with known joint angles are recovered.

A synthetic "human" hand is a robot hand in known joint angles whose fingertips (forward kinematics of the
simulator's model) are mapped back through the inverse of the retargeting's alignment: retargeting them must give
the known angles back.
"""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_egox import layout
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.hand_retargeting import (
    DIP_PER_PIP,
    SMOOTHING_CUTOFF,
    HandRetargeter,
    SideRetargeter,
    human_postures,
    retarget_settings,
)

NUM_FRAMES = 20
HANDS = [("g1", "left"), ("g1", "right"), ("xarm7", "right")]


def _trajectory(hand: SideRetargeter, seed: int, num_frames: int = NUM_FRAMES) -> np.ndarray:
    """Known joint angles (N, joints): from the open posture to a random posture inside the limits (flexion
    joints bent forward, as fingers are), along a smooth path."""
    rng = np.random.default_rng(seed)
    lower, upper = np.maximum(hand.lower, 0.0), hand.upper
    start = np.clip(hand.open_posture[hand.leaders], hand.lower, hand.upper)
    end = rng.uniform(lower + 0.1 * (upper - lower), upper - 0.1 * (upper - lower))
    s = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, num_frames))[:, None]
    return np.array([hand.expand(x) for x in start + (end - start) * s])


def _human_fingertips(hand: SideRetargeter, angles: np.ndarray) -> np.ndarray:
    """(N, 5, 3) human fingertips whose retargeting targets are the robot's keypoints at ``angles``."""
    tips = np.zeros((len(angles), 5, 3))
    tips[:, hand.fingertips] = hand.alignment.invert(np.array([hand.keypoints_at(q) for q in angles]))
    return tips


@pytest.fixture(scope="module")
def sides() -> dict[tuple[str, str], SideRetargeter]:
    return {key: SideRetargeter(*key) for key in HANDS}


@pytest.mark.parametrize("key", HANDS)
def test_known_joint_angles_are_recovered(sides, key):
    hand = sides[key]
    for seed in range(2):
        truth = _trajectory(hand, seed)
        angles, valid = hand.retarget(_human_fingertips(hand, truth), np.ones((NUM_FRAMES, 5), bool))
        assert valid.all()
        # The temporal smoothing lags a little behind a fast motion (the whole range in 20 frames).
        np.testing.assert_allclose(angles, truth, atol=0.05)
        np.testing.assert_allclose(angles[-1], truth[-1], atol=0.02)
        assert np.all(angles >= hand.lower.min() - 1e-9)


@pytest.mark.parametrize("key", HANDS)
def test_without_smoothing_the_recovery_is_exact(key):
    hand = SideRetargeter(*key, temporal_weight=0.0, cutoff=None)
    truth = _trajectory(hand, seed=0)
    angles, _ = hand.retarget(_human_fingertips(hand, truth), np.ones((NUM_FRAMES, 5), bool))
    np.testing.assert_allclose(angles, truth, atol=2e-3)


def test_coupled_joints_follow_their_leaders(sides):
    """LEAP distal joints follow the middle ones (the retargeting's coupling); the Inspire hand's mimic joints
    follow in the simulator's forward kinematics, so its recovery above relies on them."""
    hand = sides[("xarm7", "right")]
    angles, _ = hand.retarget(_human_fingertips(hand, _trajectory(hand, 3)), np.ones((NUM_FRAMES, 5), bool))
    names = list(hand.joint_names)
    for follower, leader in (("index_dip", "index_pip"), ("ring_dip", "ring_pip"), ("thumb_ipl", "thumb_mcp")):
        np.testing.assert_allclose(angles[:, names.index(follower)], DIP_PER_PIP * angles[:, names.index(leader)])


@pytest.mark.parametrize("key", HANDS)
def test_unreachable_fingertips_stay_inside_the_joint_limits(key):
    hand = SideRetargeter(*key, cutoff=None)  # the solver's own bounds, not the smoothing's final clip
    far = 5.0 * _human_fingertips(hand, _trajectory(hand, 1))  # five times too far: beyond any joint range
    angles, _ = hand.retarget(far, np.ones((NUM_FRAMES, 5), bool))
    assert np.all(np.isfinite(angles))
    leaders = angles[:, hand.leaders]
    assert np.all(leaders >= hand.lower - 1e-9) and np.all(leaders <= hand.upper + 1e-9)
    assert np.isclose(leaders, hand.lower).any() or np.isclose(leaders, hand.upper).any()


def test_warm_start_keeps_the_branch_a_cold_start_misses(sides):
    """Flexing one LEAP finger reaches a tip from two joint configurations; the previous frame picks the right one."""
    hand = sides[("xarm7", "right")]
    truth = _trajectory(hand, seed=0)
    tips = _human_fingertips(hand, truth)
    warm, _ = hand.retarget(tips, np.ones((NUM_FRAMES, 5), bool))
    targets = hand.alignment.apply(tips[-1, hand.fingertips])
    cold = hand.solve(targets, np.ones(len(targets), bool), previous=None)
    np.testing.assert_allclose(warm[-1], truth[-1], atol=0.02)
    np.testing.assert_allclose(hand.keypoints_at(warm[-1]), targets, atol=1e-3)
    assert np.abs(cold - truth[-1]).max() > 0.1


@pytest.mark.parametrize("key", HANDS)
def test_temporal_smoothing_damps_tracking_noise_without_lag(key):
    """2 mm of jitter on every fingertip of a hand that closes: the smoothed joints jitter far less, and follow
    the motion as closely as the unsmoothed ones."""
    errors, jitter = {}, {}
    for cutoff in (None, SMOOTHING_CUTOFF):
        hand = SideRetargeter(*key, cutoff=cutoff)
        truth = _trajectory(hand, seed=0, num_frames=40)
        noise = np.random.default_rng(7).normal(scale=0.002 / hand.alignment.scale, size=(40, 5, 3))
        angles, _ = hand.retarget(_human_fingertips(hand, truth) + noise, np.ones((40, 5), bool))
        errors[cutoff] = np.abs(angles - truth).mean()
        jitter[cutoff] = np.abs(np.diff(angles - truth, n=2, axis=0)).mean()
    assert jitter[SMOOTHING_CUTOFF] < 0.5 * jitter[None]
    assert errors[SMOOTHING_CUTOFF] < errors[None]


def test_invalid_fingertips_mask_and_hold_only_the_joints_that_move_them(sides):
    hand = sides[("g1", "right")]
    truth = _trajectory(hand, seed=1)
    valid = np.ones((NUM_FRAMES, 5), bool)
    valid[8:12, 1] = False  # the index tip is lost for four frames
    valid[15, :] = False  # the whole hand is lost for one frame
    angles, ok = hand.retarget(_human_fingertips(hand, truth), valid)
    index = hand.joint_names.index("right_index")
    others = [j for j in range(len(hand.joint_names)) if j != index]
    assert not ok[8:12, index].any() and ok[8:12][:, others].all()
    assert not ok[15].any() and ok[16:].all()
    np.testing.assert_allclose(angles[8:12, index], angles[7, index], atol=1e-3)  # held while lost (unfiltered)
    np.testing.assert_allclose(angles[8:12][:, others], truth[8:12][:, others], atol=0.05)
    np.testing.assert_allclose(angles[15], angles[14], atol=1e-3)


@pytest.mark.parametrize("key", HANDS)
def test_closing_the_human_hand_closes_the_robot_hand(sides, key):
    """The alignment takes the simulated human hand's open and closed postures to the robot's."""
    hand = sides[key]
    human = human_postures(key[1])
    valid = np.ones((2, 5), bool)
    opened, closed = (hand.retarget(human[[i]], valid[[i]])[0][0] for i in (0, 1))
    robot_open, robot_closed = np.asarray(hand.effector.open_posture), np.asarray(hand.effector.closed_posture)
    names = hand.joint_names
    flexion = [i for i, n in enumerate(names) if n.endswith(("_mcp", "_pip", "index", "middle", "ring", "pinky"))]
    assert flexion
    # Each digit's total flexion goes most of the robot's own way from open to closed.
    assert np.all(closed[flexion] - opened[flexion] > -0.05)
    assert (closed[flexion] - opened[flexion]).sum() > 0.6 * (robot_closed[flexion] - robot_open[flexion]).sum()


def test_episode_slot_follows_the_robot_joint_order():
    g1 = HandRetargeter("g1")
    tips = {side: np.full((3, 5, 3), [0.08, 0.0, 0.05]) for side in layout.SIDES}
    valid = {"left": np.ones((3, 5), bool), "right": np.zeros((3, 5), bool)}
    values, ok = g1.retarget_episode(tips, valid)
    assert values.shape == ok.shape == (3, layout.EE_JOINT_DIM)
    assert g1.joint_names == get_embodiment("g1").ee_joint_names
    assert ok[:, :6].all() and not ok[:, 6:].any()  # left hand first, the right one lost
    assert np.all(values[:, 6:] == 0.0)
    xarm7 = HandRetargeter("xarm7")
    values, ok = xarm7.retarget_episode({"left": tips["left"]}, {"left": valid["left"]})
    assert not ok.any() and not values.any()  # xArm7 has only a right hand, and it was never tracked


def test_unknown_hand_is_refused_and_settings_name_the_joints():
    with pytest.raises(ValueError, match="cannot retarget to 'z1'"):
        HandRetargeter("z1")
    assert retarget_settings(None) == {}
    settings = retarget_settings("xarm7")
    assert settings["retarget_hand"] == "xarm7"
    assert settings["retarget_ee_joint_names"] == list(get_embodiment("xarm7").ee_joint_names)
