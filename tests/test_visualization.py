"""The rerun recording of an EgoX episode, read back from the .rrd: entities, values, masks and cleared slots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rrd_testing import read_rrd

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_writer import EgoXDatasetWriter
from lerobot_egox.visualization import record_episode

FRAMES = 12
LEFT_MISSING = range(4, 7)
TIPS = np.array([[0.03, 0.04, 0.0], [0.09, 0.02, 0.0], [0.1, 0.0, 0.0], [0.09, -0.02, 0.0], [0.07, -0.04, 0.0]])


def wrist(side: str, t: int) -> np.ndarray:
    return geometry.se3(np.eye(3), [0.4 + 0.01 * t, 0.1 if side == "left" else -0.1, -0.2])


@pytest.fixture(scope="module")
def human_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One human episode whose left hand is missing at LEFT_MISSING, and whose last action is masked."""
    root = tmp_path_factory.mktemp("viz") / "human"
    with EgoXDatasetWriter(root, image_size=(32, 32), source="test") as writer:
        for t in range(FRAMES):
            state = {"body_pose": geometry.se3(np.eye(3), [0.0, -0.01 * t, 0.0])}
            action = {"body_pose": geometry.se3(np.eye(3), [0.0, -0.01 * (t + 1), 0.0]) if t < FRAMES - 1 else None}
            for side in layout.SIDES:
                missing = side == "left" and t in LEFT_MISSING
                state[f"{side}_ee_pose"] = None if missing else wrist(side, t)
                state[f"{side}_ee_keypoints"] = None if missing else TIPS
                last = t == FRAMES - 1
                action[f"{side}_ee_pose"] = None if missing or last else wrist(side, t + 1)
                action[f"{side}_ee_keypoints"] = None if missing or last else TIPS
            writer.add_frame(
                embodiment="human",
                image=np.full((32, 32, 3), 10 * t, dtype=np.uint8),
                task="wave",
                state=state,
                action=action,
            )
        writer.save_episode()
    return root


def test_episode_recording_has_every_entity_with_the_dataset_values(human_dataset: Path, tmp_path: Path):
    rrd = tmp_path / "episode.rrd"
    record_episode(human_dataset, 0, save=rrd)
    data = read_rrd(rrd)
    for entity in (
        "/camera/main",
        "/world",
        "/world/body",
        "/world/body/left_ee",
        "/world/body/right_ee/keypoints",
        "/world/body/targets/right_ee",
        "/world/body/targets/left_ee/keypoints",
        "/world/targets/body",
        "/masks/state/left_ee_pose",
        "/masks/action/right_ee_keypoints",
        "/embodiment",
        "/embodiment/id",
        "/task",
    ):
        assert entity in data, f"{entity} missing from the recording"
    assert len(data["/camera/main"]["Image:buffer"]) == FRAMES
    right = data["/world/body/right_ee"]["Transform3D:translation"]
    for t in range(FRAMES):
        np.testing.assert_allclose(right[t][0], wrist("right", t)[:3, 3], atol=1e-6)
    np.testing.assert_allclose(data["/world/body"]["Transform3D:translation"][5][0], [0, -0.05, 0], atol=1e-6)
    np.testing.assert_allclose(data["/world/body/right_ee/keypoints"]["Points3D:positions"][0], TIPS, atol=1e-6)
    target = data["/world/body/targets/right_ee"]["Transform3D:translation"]
    np.testing.assert_allclose(target[3][0], wrist("right", 4)[:3, 3], atol=1e-6)
    assert data["/embodiment"]["TextLog:text"][0][0].startswith("human (id 0)")
    assert data["/task"]["TextLog:text"][0] == ["wave"]


def test_masks_are_on_the_timeline_and_masked_slots_are_cleared(human_dataset: Path, tmp_path: Path):
    rrd = tmp_path / "episode.rrd"
    record_episode(human_dataset, 0, save=rrd)
    data = read_rrd(rrd)
    left_mask = data["/masks/state/left_ee_pose"]["Scalars:scalars"]
    assert [left_mask[t][0] for t in range(FRAMES)] == [0.0 if t in LEFT_MISSING else 1.0 for t in range(FRAMES)]
    assert sorted(data["/world/body/left_ee"]["Clear:is_recursive"]) == list(LEFT_MISSING)
    assert FRAMES - 1 in data["/world/body/targets/right_ee"]["Clear:is_recursive"]
    assert data["/masks/action/body_pose"]["Scalars:scalars"][FRAMES - 1] == [0.0]


def test_unknown_episode_is_an_error(human_dataset: Path):
    with pytest.raises(ValueError, match="episode 3 does not exist"):
        record_episode(human_dataset, 3)
