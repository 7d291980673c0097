import json

import numpy as np
import pytest

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_writer import EgoXDatasetWriter
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.errors import EgoXDataError

IMAGE = np.zeros((32, 32, 3), dtype=np.uint8)


def z1_frame(**overrides):
    """A valid z1 frame: body pose, right EE pose, 3 tool keypoints, 6 joints; action = right EE pose."""
    pose = geometry.se3(geometry.matrix_from_quat(np.array([0.9, 0.1, 0.3, 0.0])), [0.4, -0.1, -0.3])
    frame = {
        "embodiment": "z1",
        "image": IMAGE,
        "task": "scoop",
        "state": {
            "body_pose": np.eye(4),
            "right_ee_pose": pose,
            "right_ee_keypoints": np.array([[0.1, 0, 0], [0.08, 0.02, 0], [0.08, -0.02, 0]]),
            "robot_joints": np.linspace(-1, 1, 6),
        },
        "action": {"right_ee_pose": geometry.pose9_from_transform(pose)},
    }
    frame.update(overrides)
    return frame


def test_written_frames_fill_the_layout_and_masks(tmp_path):
    root = tmp_path / "z1"
    with EgoXDatasetWriter(root, image_size=(32, 32), source="test") as writer:
        for _ in range(3):
            writer.add_frame(**z1_frame())
        writer.add_frame(**z1_frame(state_valid={"right_ee_keypoints": False}))
        writer.save_episode()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/z1", root=root)
    assert dataset.num_frames == 4 and dataset.meta.robot_type == layout.ROBOT_TYPE and dataset.fps == layout.FPS
    item = dataset[0]
    state, mask = item[layout.STATE_KEY].numpy(), item[layout.STATE_MASK_KEY].numpy()
    spec = get_embodiment("z1")
    assert np.array_equal(mask, spec.state_mask)
    assert np.all(state[mask == 0] == 0)
    right = layout.STATE.offsets["right_ee_pose"]
    expected = geometry.pose9_from_transform(z1_frame()["state"]["right_ee_pose"])
    assert np.allclose(state[right], expected, atol=1e-6)
    assert int(item[layout.EMBODIMENT_ID_KEY]) == spec.id
    last = dataset[3]
    keypoints = layout.STATE.offsets["right_ee_keypoints"]
    assert not last[layout.STATE_MASK_KEY][keypoints].any() and not last[layout.STATE_KEY][keypoints].any()
    meta = json.loads((root / layout.EGOX_META_FILE).read_text())
    assert meta["egox_schema"] == layout.SCHEMA_VERSION and meta["image_size"] == [32, 32]
    assert meta["episodes"] == {"z1": {"episodes": 1, "frames": 4}}
    assert meta["sources"][0]["source"] == "test"
    assert meta["layout"] == layout.layout_description()


@pytest.mark.parametrize(
    ("overrides", "field", "reason"),
    [
        ({"embodiment": "spot"}, "observation.embodiment_id", "unknown embodiment 'spot'"),
        (
            {"action": {"right_ee_pose": np.zeros(9), "left_ee_pose": np.zeros(9)}},
            "action.left_ee_pose",
            "not filled by embodiment 'z1'",
        ),
        ({"action": {"right_ee_pose": np.zeros(7)}}, "action.right_ee_pose", "shape (7,)"),
        (
            {"action": {"right_ee_pose": np.r_[np.nan, np.zeros(2), 1, 0, 0, 0, 1, 0]}},
            "action.right_ee_pose",
            "non-finite",
        ),
        (
            {"action": {"right_ee_pose": np.r_[1e39, np.zeros(2), 1, 0, 0, 0, 1, 0]}},
            "action.right_ee_pose",
            "non-finite values in valid dimensions ['right_ee_pose.x'] as stored in float32 (given [1e+39]",
        ),
        (
            {"state": dict(z1_frame()["state"], right_ee_keypoints=np.full((3, 3), -4e38))},
            "observation.state.right_ee_keypoints",
            "as stored in float32",
        ),
        ({"action": {"right_ee_pose": np.r_[np.zeros(3), 1, 0, 0, 0.5, 1, 0]}}, "action.right_ee_pose", "orthonormal"),
        ({"action": {}}, "action", "missing slots ['right_ee_pose']"),
        ({"image": np.zeros((32, 32, 3), dtype=np.float32)}, "observation.images.main", "expected uint8"),
    ],
)
def test_bad_frames_name_the_field_and_frame(tmp_path, overrides, field, reason):
    root = tmp_path / "bad"
    with pytest.raises(EgoXDataError) as info, EgoXDatasetWriter(root, image_size=(32, 32)) as writer:
        writer.add_frame(**z1_frame())
        writer.add_frame(**z1_frame(**overrides))
    assert info.value.field == field and info.value.frame == 1 and info.value.episode == 0
    assert reason in str(info.value)
    assert not root.exists()
    assert not list(tmp_path.iterdir()), "no staging directory may be left behind"


def test_non_rigid_4x4_pose_is_rejected(tmp_path):
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    state = dict(z1_frame()["state"], body_pose=sheared)
    with (
        pytest.raises(EgoXDataError, match="not a rigid transform") as info,
        EgoXDatasetWriter(tmp_path / "d") as writer,
    ):
        writer.add_frame(**z1_frame(state=state, image=np.zeros((96, 96, 3), np.uint8)))
    assert info.value.field == "observation.state.body_pose"


def test_nan_in_an_invalid_slot_is_stored_as_masked_zero(tmp_path):
    state = dict(z1_frame()["state"], right_ee_keypoints=np.full((3, 3), np.nan))
    with EgoXDatasetWriter(tmp_path / "d", image_size=(32, 32)) as writer:
        writer.add_frame(**z1_frame(state=state, state_valid={"right_ee_keypoints": False}))
        writer.save_episode()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    item = LeRobotDataset("local/d", root=tmp_path / "d")[0]
    assert np.isfinite(item[layout.STATE_KEY].numpy()).all()


def test_failure_midway_leaves_no_dataset_and_existing_roots_are_protected(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="converter crashed"), EgoXDatasetWriter(root, image_size=(32, 32)) as writer:
        writer.add_frame(**z1_frame())
        writer.save_episode()
        raise RuntimeError("converter crashed")
    assert not root.exists() and not list(tmp_path.iterdir())
    root.mkdir()
    with pytest.raises(FileExistsError):
        EgoXDatasetWriter(root)


def test_empty_and_unsaved_datasets_are_refused(tmp_path):
    with pytest.raises(EgoXDataError, match="no episodes"), EgoXDatasetWriter(tmp_path / "a", image_size=(32, 32)):
        pass
    with (
        pytest.raises(EgoXDataError, match="unsaved frames"),
        EgoXDatasetWriter(tmp_path / "b", image_size=(32, 32)) as w,
    ):
        w.add_frame(**z1_frame())
    assert not list(tmp_path.iterdir())


def test_discarded_episodes_are_not_written_or_counted(tmp_path):
    with EgoXDatasetWriter(tmp_path / "d", image_size=(32, 32)) as writer:
        writer.add_frame(**z1_frame())
        writer.discard_episode()
        writer.add_frame(**z1_frame())
        writer.add_frame(**z1_frame())
        writer.save_episode()
    stats = json.loads((tmp_path / "d" / "meta" / "stats.json").read_text())
    assert stats["observation.state@z1"]["count"] == [2]
    meta = json.loads((tmp_path / "d" / layout.EGOX_META_FILE).read_text())
    assert meta["episodes"]["z1"] == {"episodes": 1, "frames": 2}


def test_too_small_video_frames_are_refused_up_front(tmp_path):
    with pytest.raises(ValueError, match="below 32 pixels"):
        EgoXDatasetWriter(tmp_path / "tiny", image_size=(16, 16))


def human_frame(**overrides):
    """A valid human frame: head egomotion, both wrists and their fingertips, and the same as action."""
    tips = np.array(
        [[-0.04, -0.02, 0.06], [0.07, -0.03, 0.05], [0.07, -0.01, 0.05], [0.07, 0.01, 0.05], [0.06, 0.03, 0.05]]
    )
    slots = {"body_pose": np.eye(4)}
    for side in layout.SIDES:
        slots |= {f"{side}_ee_pose": geometry.se3(np.eye(3), [0.4, 0.1, -0.2]), f"{side}_ee_keypoints": tips}
    frame = {"embodiment": "human", "image": IMAGE, "task": "pick", "state": dict(slots), "action": dict(slots)}
    frame.update(overrides)
    return frame


def test_a_human_frame_may_carry_retargeted_ee_joints_only_where_valid(tmp_path):
    root = tmp_path / "human"
    joints = np.zeros(layout.EE_JOINT_DIM)
    joints[:16] = np.linspace(0.1, 1.6, 16)
    valid = np.arange(layout.EE_JOINT_DIM) < 16
    valid[3] = False  # one joint lost in this frame
    with EgoXDatasetWriter(root, image_size=(32, 32)) as writer:
        frame = human_frame()
        writer.add_frame(
            **frame | {"state": frame["state"] | {"ee_joints": joints}, "state_valid": {"ee_joints": valid}}
        )
        writer.add_frame(**human_frame())  # without retargeting: the slot stays masked
        writer.save_episode()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/human", root=root)
    slot = layout.STATE.offsets["ee_joints"]
    first, second = dataset[0], dataset[1]
    np.testing.assert_array_equal(first[layout.STATE_MASK_KEY][slot].numpy(), valid)
    np.testing.assert_allclose(first[layout.STATE_KEY][slot].numpy(), np.where(valid, joints, 0.0), atol=1e-6)
    assert not second[layout.STATE_MASK_KEY][slot].any() and int(first[layout.EMBODIMENT_ID_KEY]) == 0
    frame = z1_frame()
    with EgoXDatasetWriter(tmp_path / "z1", image_size=(32, 32)) as writer:
        with pytest.raises(EgoXDataError, match="not filled by embodiment 'z1'") as err:
            writer.add_frame(**frame | {"state": frame["state"] | {"ee_joints": joints}})
        assert err.value.field == "observation.state.ee_joints"
        writer.add_frame(**z1_frame())
        writer.save_episode()
