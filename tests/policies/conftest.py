"""Fixtures of the policy tests."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def z1_xarm7_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finetuning target: a new embodiment (z1) and a known one (xarm7) with other statistics."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "z1_xarm7"
    return write_synthetic_dataset(root, embodiments=("z1", "xarm7"), episodes=2, frames=30, seed=7)


@pytest.fixture(scope="session")
def human_z1_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A human (no joints at all, bimanual, moving head) and z1 (no EE joints, no keypoint actions) mixture."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "human_z1"
    return write_synthetic_dataset(root, embodiments=("human", "z1"), episodes=1, frames=24, seed=3)


HUMAN_FRAMES = 24
# Frames of each episode whose right-hand action is invalid (the hand leaves the view mid-episode).
RIGHT_HAND_LOST = range(9, 15)
SIDES = ("left", "right")


@pytest.fixture(scope="session")
def hand_leaves_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Human episodes whose right-hand action mask changes mid-episode (``action_valid`` False on some frames), so
    a 30-step chunk starting before those frames has masked future targets the current frame's mask calls valid."""
    import numpy as np

    from lerobot_egox.dataset_writer import EgoXDatasetWriter

    root = tmp_path_factory.mktemp("datasets") / "hand_leaves"
    rng = np.random.default_rng(11)
    identity6d = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    with EgoXDatasetWriter(root, repo_id="local/hand_leaves", image_size=(32, 32), source="test") as writer:
        for _ in range(2):
            xyz = np.cumsum(rng.normal(0.0, 0.01, (HUMAN_FRAMES + 1, 2, 3)), axis=0) + np.array([0.4, 0.0, -0.2])
            keypoints = rng.normal(0.0, 0.05, (HUMAN_FRAMES + 1, 2, 15))
            slots = [
                {
                    "body_pose": np.concatenate([np.zeros(3), identity6d]),
                    **{f"{side}_ee_pose": np.concatenate([xyz[t, i], identity6d]) for i, side in enumerate(SIDES)},
                    **{f"{side}_ee_keypoints": keypoints[t, i] for i, side in enumerate(SIDES)},
                }
                for t in range(HUMAN_FRAMES + 1)
            ]
            for t in range(HUMAN_FRAMES):
                lost = t in RIGHT_HAND_LOST
                writer.add_frame(
                    embodiment="human",
                    image=rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                    task="reach",
                    state=slots[t],
                    action=slots[t + 1],
                    action_valid={"right_ee_pose": not lost, "right_ee_keypoints": not lost},
                )
            writer.save_episode()
    return root


@pytest.fixture(scope="session")
def retargeted_human_xarm7_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Human episodes whose ``ee_joints`` hold hand joints retargeted to xArm7's LEAP hand (recorded as such in
    ``meta/egox.json``), merged with xArm7 episodes: what ``egox-collect --retarget_hand xarm7`` and ``egox-merge``
    give."""
    import numpy as np

    from lerobot_egox import layout
    from lerobot_egox.dataset_writer import EgoXDatasetWriter
    from lerobot_egox.embodiments import get_embodiment
    from lerobot_egox.hand_retargeting import retarget_settings
    from lerobot_egox.merging import merge_datasets
    from lerobot_egox.synthetic import write_synthetic_dataset

    parts = tmp_path_factory.mktemp("datasets")
    rng = np.random.default_rng(13)
    identity6d = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    n_hand = len(get_embodiment("xarm7").ee_joint_names)
    human = parts / "human_retargeted"
    with EgoXDatasetWriter(
        human, image_size=(32, 32), source="test", settings=retarget_settings("xarm7"), use_videos=False
    ) as writer:
        for _ in range(2):
            xyz = np.cumsum(rng.normal(0.0, 0.01, (HUMAN_FRAMES + 1, 2, 3)), axis=0) + np.array([0.4, 0.0, -0.2])
            keypoints = rng.normal(0.0, 0.05, (HUMAN_FRAMES + 1, 2, 15))
            hand = np.cumsum(rng.normal(0.0, 0.05, (HUMAN_FRAMES + 1, n_hand)), axis=0) + 0.5
            slots = [
                {
                    "body_pose": np.concatenate([np.zeros(3), identity6d]),
                    **{f"{side}_ee_pose": np.concatenate([xyz[t, i], identity6d]) for i, side in enumerate(SIDES)},
                    **{f"{side}_ee_keypoints": keypoints[t, i] for i, side in enumerate(SIDES)},
                }
                for t in range(HUMAN_FRAMES + 1)
            ]
            for t in range(HUMAN_FRAMES):
                writer.add_frame(
                    embodiment="human",
                    image=rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                    task="reach",
                    state={**slots[t], "ee_joints": np.pad(hand[t], (0, layout.EE_JOINT_DIM - n_hand))},
                    action=slots[t + 1],
                    state_valid={"ee_joints": np.arange(layout.EE_JOINT_DIM) < n_hand},
                )
            writer.save_episode()
    robot = write_synthetic_dataset(
        parts / "xarm7", embodiments=("xarm7",), episodes=2, frames=HUMAN_FRAMES, seed=14, use_videos=False
    )
    return merge_datasets([human, robot], parts / "human_xarm7", repo_id="local/human_xarm7")
