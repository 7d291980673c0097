"""EgoDex-layout files with a hand at known poses in front of a known camera convert to the known F_u numbers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from human_recordings import (
    INDEX_TIP_LOW_CONFIDENCE,
    LEFT_OUT_OF_VIEW,
    PITCH,
    RIGHT_LOW_CONFIDENCE,
    STEP_X,
    TIPS_WRIST,
    YAW_RATE,
    wrist_position_fu,
    wrist_rotation_fu,
    write_egodex_episode,
)

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_converters.egodex import load_egodex, source_episodes, task_description
from lerobot_egox.dataset_converters.hand_tracking import human_frames
from lerobot_egox.dataset_converters.run import convert
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.hand_retargeting import SideRetargeter, retarget_settings
from lerobot_egox.validation import validate_dataset


def _frames(path: Path, threshold: float = 0.5) -> list[dict]:
    return list(human_frames(load_egodex(path), (32, 40), threshold))


def test_known_geometry_converts_to_known_fu_values(tmp_path: Path):
    frames = _frames(write_egodex_episode(tmp_path / "task"))
    assert len(frames) == 20  # 40 frames at 30 Hz -> 20 at 15 Hz
    for k, frame in enumerate(frames):
        i = 2 * k  # the source frame of EgoX frame k
        # Body pose: the head moved STEP_X * i along world x (= -y in F_u at the start) and yawed left.
        expected_body = geometry.se3(geometry.rot_z(YAW_RATE * i), [0.0, -STEP_X * i, 0.0])
        np.testing.assert_allclose(frame["state"]["body_pose"], expected_body, atol=1e-5)
        # The right wrist: the known F_u position and orientation, whatever the camera pitch.
        if i not in RIGHT_LOW_CONFIDENCE:
            right = frame["state"]["right_ee_pose"]
            np.testing.assert_allclose(right[:3, 3], wrist_position_fu("right", i), atol=1e-5)
            np.testing.assert_allclose(right[:3, :3], wrist_rotation_fu(i), atol=1e-5)
            np.testing.assert_allclose(frame["state"]["right_ee_keypoints"], TIPS_WRIST, atol=1e-5)
        # Action: the next EgoX frame's wrist, expressed in the current F_u (which has yawed less).
        if k < len(frames) - 1 and i + 2 not in RIGHT_LOW_CONFIDENCE and i not in RIGHT_LOW_CONFIDENCE:
            dyaw = geometry.rot_z(YAW_RATE * 2)
            step = np.array([-STEP_X * 2 * np.sin(YAW_RATE * i), -STEP_X * 2 * np.cos(YAW_RATE * i), 0.0])
            np.testing.assert_allclose(
                frame["action"]["right_ee_pose"][:3, 3], step + dyaw @ wrist_position_fu("right", i + 2), atol=1e-5
            )
            np.testing.assert_allclose(frame["action"]["right_ee_keypoints"], TIPS_WRIST, atol=1e-5)
        # The video frame is the matching source frame (gray level 5 * i).
        assert abs(float(frame["image"].mean()) - 5 * i) < 4
    assert np.isclose(PITCH, np.deg2rad(30))  # the camera is pitched, F_u is not: checked by the values above


def test_masks_follow_confidence_and_visibility(tmp_path: Path):
    frames = _frames(write_egodex_episode(tmp_path / "task"))
    for k, frame in enumerate(frames):
        i = 2 * k
        assert (frame["state"]["left_ee_pose"] is None) == (i in LEFT_OUT_OF_VIEW)
        assert (frame["state"]["right_ee_pose"] is None) == (i in RIGHT_LOW_CONFIDENCE)
        tips_valid = frame["state_valid"].get("right_ee_keypoints")
        if frame["state"]["right_ee_pose"] is not None:
            expected = np.ones(15, dtype=bool)
            if i in INDEX_TIP_LOW_CONFIDENCE:
                expected[3:6] = False  # the index tip only
            np.testing.assert_array_equal(tips_valid, expected)
        next_invalid = k == len(frames) - 1 or (i + 2) in RIGHT_LOW_CONFIDENCE
        assert (frame["action"]["right_ee_pose"] is None) == next_invalid
    assert frames[-1]["action"]["body_pose"] is None
    # A threshold above every confidence masks every hand.
    assert all(f["state"]["right_ee_pose"] is None for f in _frames(write_egodex_episode(tmp_path / "t2"), 0.95))


def test_files_without_confidences_count_every_joint_confident(tmp_path: Path):
    frames = _frames(write_egodex_episode(tmp_path / "task", with_confidences=False))
    assert all(f["state"]["right_ee_pose"] is not None for f in frames)


def test_wrong_camera_convention_is_refused(tmp_path: Path):
    path = write_egodex_episode(tmp_path / "task")
    with pytest.raises(EgoXDataError, match="behind the camera") as err:
        list(human_frames(load_egodex(path, camera_convention="opengl"), (32, 40), 0.5))
    assert err.value.file == str(path)


def test_task_text_comes_from_the_description_attributes(tmp_path: Path):
    path = tmp_path / "pour_water" / "0.hdf5"
    assert task_description({"llm_description": b"pour the water"}, path) == "pour the water"
    attrs = {"llm_description": "a", "llm_description2": "b", "which_llm_description": 2}
    assert task_description(attrs, path) == "b"
    assert task_description({"description": "older file"}, path) == "older file"
    assert task_description({}, path) == "pour water"


@pytest.mark.parametrize(
    ("corrupt", "field", "frame"),
    [
        ({"transforms/rightHand": None}, "transforms/rightHand", None),
        ({"transforms/leftIndexFingerTip": lambda a: a[:, :3]}, "transforms/leftIndexFingerTip", None),
        (
            {"transforms/camera": lambda a: np.where(np.arange(40)[:, None, None] == 7, np.nan, a)},
            "transforms/camera",
            7,
        ),
        ({"confidences/leftHand": lambda a: a[:-1]}, "confidences/leftHand", None),
    ],
)
def test_bad_files_name_file_field_and_frame(tmp_path: Path, corrupt: dict, field: str, frame: int | None):
    path = write_egodex_episode(tmp_path / "task", corrupt=corrupt)
    with pytest.raises(EgoXDataError) as err:
        _frames(path)
    assert (err.value.file, err.value.field, err.value.frame) == (str(path), field, frame)


def test_video_and_pose_lengths_must_agree(tmp_path: Path):
    path = write_egodex_episode(tmp_path / "task", video_frames=36)
    with pytest.raises(EgoXDataError, match="36 frames but the poses have 40") as err:
        _frames(path)
    assert err.value.field == "video" and err.value.file == str(path.with_suffix(".mp4"))


def test_unreadable_video_is_reported(tmp_path: Path):
    path = write_egodex_episode(tmp_path / "task")
    path.with_suffix(".mp4").write_bytes(b"not a video at all")
    with pytest.raises(EgoXDataError, match="cannot open video") as err:
        _frames(path)
    assert err.value.field == "video"


def test_egodex_tree_converts_to_a_valid_dataset(egodex_tree: Path, tmp_path: Path):
    episodes = source_episodes(egodex_tree, (32, 40), 0.5)
    assert [e.name for e in episodes] == ["part1/cup_on_saucer/0.hdf5", "part1/stack_blocks/3.hdf5"]
    summary = convert(episodes, tmp_path / "out", source="egodex", settings={}, image_size=(32, 40), progress=False)
    assert (summary.episodes, summary.frames) == (2, 20 + 15)
    assert validate_dataset(tmp_path / "out") == []
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/out", root=tmp_path / "out")
    assert dataset.fps == layout.FPS and dataset.meta.total_episodes == 2
    assert set(dataset.meta.tasks.index) == {"put the cup on the saucer", "stack the blocks"}
    item = dataset[3]
    assert item[layout.IMAGE_KEY].shape == (3, 32, 40)
    assert int(item[layout.EMBODIMENT_ID_KEY]) == 0


def _known_hand_angles(num_frames: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """G1 hand angles (N, 6) closing smoothly from the open posture, and per side the human fingertips (N, 5, 3,
    wrist frame) that retarget to them (the left and right hands are mirror images)."""
    end = np.array([0.9, 0.4, 1.1, 1.0, 0.9, 0.8])
    s = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, num_frames))[:, None]
    angles, tips = None, {}
    for side in layout.SIDES:
        hand = SideRetargeter("g1", side)
        angles = hand.rest + (end - hand.rest) * s
        tips[side] = np.zeros((num_frames, 5, 3))
        tips[side][:, hand.fingertips] = hand.alignment.invert(np.array([hand.keypoints_at(q) for q in angles]))
    return angles, tips


def test_retargeted_hand_joints_recover_known_angles_and_follow_the_masks(tmp_path: Path):
    known, tips = _known_hand_angles(40)
    path = write_egodex_episode(tmp_path / "task", tips_wrist=tips)
    frames = list(human_frames(load_egodex(path), (32, 40), 0.5, retarget_hand="g1"))
    names = get_embodiment("g1").ee_joint_names
    right_index = names.index("right_index")
    for k, frame in enumerate(frames):
        i = 2 * k  # the source frame
        values, valid = frame["state"]["ee_joints"], frame["state_valid"]["ee_joints"]
        assert values.shape == valid.shape == (layout.EE_JOINT_DIM,)
        assert not valid[len(names) :].any()
        assert valid[:6].all() == (i not in LEFT_OUT_OF_VIEW) and valid[:6].any() == (i not in LEFT_OUT_OF_VIEW)
        expected_right = np.full(6, i not in RIGHT_LOW_CONFIDENCE)
        expected_right[right_index - 6] &= i not in INDEX_TIP_LOW_CONFIDENCE  # the index tip only
        np.testing.assert_array_equal(valid[6:12], expected_right)
        # The known angles come back, through F_u, resampling and HDF5's float32, wherever the hand is valid.
        for side, dims in (("left", slice(0, 6)), ("right", slice(6, 12))):
            ok = valid[dims]
            np.testing.assert_allclose(values[dims][ok], known[i][ok], atol=0.05, err_msg=f"{side} frame {k}")
    without = next(iter(human_frames(load_egodex(path), (32, 40), 0.5)))
    assert "ee_joints" not in without["state"]


def test_retargeted_egodex_tree_is_a_valid_human_dataset(egodex_tree: Path, tmp_path: Path):
    episodes = source_episodes(egodex_tree, (32, 40), 0.5, retarget_hand="xarm7")
    settings = retarget_settings("xarm7")
    convert(episodes, tmp_path / "out", source="egodex", settings=settings, image_size=(32, 40), progress=False)
    assert validate_dataset(tmp_path / "out") == []
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/out", root=tmp_path / "out")
    slot = layout.STATE.offsets["ee_joints"]
    masks = np.stack([dataset[i][layout.STATE_MASK_KEY][slot].numpy() for i in range(len(dataset))])
    assert {int(dataset[i][layout.EMBODIMENT_ID_KEY]) for i in range(len(dataset))} == {0}
    assert masks[:, :16].any() and not masks[:, 16:].any()  # the 16 LEAP joints, nothing beyond
    meta = json.loads((tmp_path / "out" / layout.EGOX_META_FILE).read_text())
    assert meta["sources"][0]["settings"]["retarget_ee_joint_names"] == list(get_embodiment("xarm7").ee_joint_names)
