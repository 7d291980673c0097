"""The generic hand-tracking format (npz and HDF5) converts the known scene to the known F_u numbers."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from human_recordings import (
    LEFT_OUT_OF_VIEW,
    NUM_FRAMES,
    TIPS_WRIST,
    generic_arrays,
    wrist_position_fu,
    write_mp4,
    write_npz,
)

from lerobot_egox.dataset_converters.hand_tracking import (
    human_frames,
    load_hand_tracking,
    source_episodes,
)
from lerobot_egox.dataset_converters.run import convert
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.validation import validate_dataset

SIZE = (32, 32)


def test_npz_episode_gives_known_values(tmp_path: Path):
    frames = list(human_frames(load_hand_tracking(write_npz(tmp_path / "ep.npz")), SIZE, 0.5))
    assert len(frames) == 20 and frames[0]["task"] == "fold the towel"
    for k, frame in enumerate(frames):
        i = 2 * k
        np.testing.assert_allclose(frame["state"]["right_ee_pose"][:3, 3], wrist_position_fu("right", i), atol=1e-6)
        np.testing.assert_allclose(frame["state"]["right_ee_keypoints"], TIPS_WRIST, atol=1e-6)
        assert (frame["state"]["left_ee_pose"] is None) == (i in LEFT_OUT_OF_VIEW)
        index_valid = frame["state_valid"]["right_ee_keypoints"][3:6]
        assert index_valid.all() == (i not in (6,))  # frames 5-7 -> EgoX frame 3 (source 6)


def test_hdf5_with_attributes_and_one_hand(tmp_path: Path):
    path = tmp_path / "ep.h5"
    with h5py.File(path, "w") as f:
        for name, value in generic_arrays(sides=("right",)).items():
            if value.ndim:
                f.create_dataset(name, data=value)
            else:
                f.attrs[name] = value
        f.attrs["task"] = b"wipe the table"
    write_mp4(path.with_suffix(".mp4"), NUM_FRAMES)
    frames = list(human_frames(load_hand_tracking(path), SIZE, 0.5))
    assert frames[0]["task"] == "wipe the table"
    assert all(f["state"]["left_ee_pose"] is None and f["action"]["left_ee_pose"] is None for f in frames)
    np.testing.assert_allclose(frames[4]["state"]["right_ee_pose"][:3, 3], wrist_position_fu("right", 8), atol=1e-6)


def test_opengl_camera_convention_gives_the_same_values(tmp_path: Path):
    arrays = generic_arrays()
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes
    path = write_npz(
        tmp_path / "ep.npz", camera_pose=arrays["camera_pose"] @ flip, camera_convention=np.array("opengl")
    )
    frames = list(human_frames(load_hand_tracking(path), SIZE, 0.5))
    np.testing.assert_allclose(frames[2]["state"]["right_ee_pose"][:3, 3], wrist_position_fu("right", 4), atol=1e-6)
    assert frames[6]["state"]["left_ee_pose"] is None  # visibility also follows the convention


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"fps": None}, "fps"),
        ({"right_keypoints": np.zeros((NUM_FRAMES, 20, 3))}, "right_keypoints"),
        ({"camera_pose": None}, "camera_pose"),
    ],
)
def test_bad_generic_files_name_the_field(tmp_path: Path, override: dict, field: str):
    path = write_npz(tmp_path / "ep.npz", **override)
    with pytest.raises(EgoXDataError) as err:
        list(human_frames(load_hand_tracking(path), SIZE, 0.5))
    assert err.value.field == field and err.value.file == str(path)


def test_directory_of_generic_files_converts(tmp_path: Path):
    src = tmp_path / "src"
    src.mkdir()
    write_npz(src / "a.npz")
    write_npz(src / "b.npz", task=np.array("stir the soup"))
    episodes = source_episodes(src, SIZE, 0.5)
    assert [e.name for e in episodes] == ["a.npz", "b.npz"]
    convert(episodes, tmp_path / "out", source="generic", settings={}, image_size=SIZE, progress=False)
    assert validate_dataset(tmp_path / "out") == []


def test_generic_files_retarget_to_a_robot_hand(tmp_path: Path):
    """Frames 5-7 of the generic file lose the index tips (EgoX frame 3): only the index joints are masked."""
    frames = list(human_frames(load_hand_tracking(write_npz(tmp_path / "ep.npz")), SIZE, 0.5, retarget_hand="xarm7"))
    names = get_embodiment("xarm7").ee_joint_names
    index = [i for i, name in enumerate(names) if name.startswith("index_")]
    for k, frame in enumerate(frames):
        valid = frame["state_valid"]["ee_joints"]
        assert np.all(np.isfinite(frame["state"]["ee_joints"]))
        assert not valid[len(names) :].any()
        np.testing.assert_array_equal(valid[index], k != 3)
        assert valid[[i for i in range(len(names)) if i not in index]].all()
    episodes = source_episodes(tmp_path, SIZE, 0.5, retarget_hand="xarm7")
    convert(episodes, tmp_path / "out", source="hand_tracking", settings={}, image_size=SIZE, progress=False)
    assert validate_dataset(tmp_path / "out") == []
