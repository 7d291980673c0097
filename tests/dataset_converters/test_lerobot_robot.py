"""The robot converter on a joint-space dataset written by plain ``LeRobotDataset.create`` and a test MJCF arm.

EE poses are checked against forward kinematics computed here by hand (products of elementary transforms), not
against MuJoCo, so the model loading, joint mapping, F_u construction and frame changes are all exercised.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from robot_recordings import (
    ARM_XML,
    CAMERA_POS,
    MAPPING,
    SOURCE_NAMES,
    TOOL_POINTS,
    hand_fk,
    joint_trajectory,
    write_joint_space_dataset,
    write_v21_copy,
)

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_converters.run import convert
from lerobot_egox.validation import validate_dataset


@pytest.fixture(scope="module")
def joint_space_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_joint_space_dataset(tmp_path_factory.mktemp("robot") / "z1_joint_space")


@pytest.fixture
def mapping_file(tmp_path: Path) -> Path:
    (tmp_path / "arm.xml").write_text(ARM_XML)
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps(MAPPING))
    return path


def _read(root: Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((root / "data").rglob("*.parquet")))
    return {key: np.stack(table[key].to_numpy(zero_copy_only=False)) for key in table.column_names}


def test_joint_space_dataset_converts_to_fk_poses(joint_space_dataset: Path, mapping_file: Path, tmp_path: Path):
    from lerobot_egox.dataset_converters.lerobot_robot import source_episodes

    episodes, settings = source_episodes(joint_space_dataset, "z1", mapping_file, (32, 32), work=tmp_path / "out")
    summary = convert(episodes, tmp_path / "out", source="test", settings=settings, image_size=(32, 32))
    assert summary.episodes == 2 and summary.frames == 40  # 40 source frames at 30 Hz -> 20 at 15 Hz
    assert validate_dataset(tmp_path / "out") == []
    data = _read(tmp_path / "out")
    state, action = data[layout.STATE_KEY], data[layout.ACTION_KEY]
    split_state, split_action = layout.STATE.split(state), layout.ACTION.split(action)
    for row in range(len(state)):
        episode, k = int(data["episode_index"][row]), int(data["frame_index"][row])
        source_state, source_action = joint_trajectory(episode, 40)
        q, q_cmd = source_state[2 * k, :6].astype(np.float64), source_action[2 * k, :6].astype(np.float64)
        # F_u is world-aligned at the camera (the camera looks along +x, pitched down): EE in F_u = world - camera.
        expected = hand_fk(q)
        expected[:3, 3] -= CAMERA_POS
        np.testing.assert_allclose(
            split_state["right_ee_pose"][row], geometry.pose9_from_transform(expected), atol=2e-5
        )
        expected_cmd = hand_fk(q_cmd)
        expected_cmd[:3, 3] -= CAMERA_POS
        np.testing.assert_allclose(
            split_action["right_ee_pose"][row], geometry.pose9_from_transform(expected_cmd), atol=2e-5
        )
        np.testing.assert_allclose(split_state["right_ee_keypoints"][row, :9], TOOL_POINTS.reshape(-1), atol=2e-5)
        np.testing.assert_allclose(split_state["robot_joints"][row, :6], q, atol=1e-6)
        np.testing.assert_allclose(split_state["body_pose"][row], geometry.pose9_from_transform(np.eye(4)), atol=1e-6)
    assert set(data[layout.EMBODIMENT_ID_KEY].reshape(-1)) == {5}
    meta = json.loads((tmp_path / "out" / layout.EGOX_META_FILE).read_text())
    assert meta["sources"][0]["settings"]["mapping"] == MAPPING


def test_next_state_actions_mask_the_last_frame(joint_space_dataset: Path, mapping_file: Path, tmp_path: Path):
    from lerobot_egox.dataset_converters.lerobot_robot import source_episodes

    mapping = dict(MAPPING, action_source="next_state")
    mapping_file.write_text(json.dumps(mapping))
    episodes, settings = source_episodes(joint_space_dataset, "z1", mapping_file, (32, 32))
    convert(episodes[:1], tmp_path / "out", source="test", settings=settings, image_size=(32, 32), progress=False)
    data = _read(tmp_path / "out")
    pose = layout.ACTION.offsets["right_ee_pose"]
    np.testing.assert_allclose(
        data[layout.ACTION_KEY][:-1, pose], data[layout.STATE_KEY][1:, layout.STATE.offsets["right_ee_pose"]]
    )
    assert data[layout.ACTION_MASK_KEY][-1].sum() == 0 and data[layout.ACTION_MASK_KEY][0, pose].all()


def test_v21_source_is_converted_through_lerobot_first(joint_space_dataset: Path, mapping_file: Path, tmp_path: Path):
    from lerobot_egox.dataset_converters.lerobot_robot import source_episodes

    v21 = write_v21_copy(joint_space_dataset, tmp_path / "v21")
    before = sorted(p.relative_to(v21) for p in v21.rglob("*"))
    episodes, settings = source_episodes(v21, "z1", mapping_file, (32, 32), work=tmp_path / "from_v21")
    convert(episodes, tmp_path / "from_v21", source="t", settings=settings, image_size=(32, 32), progress=False)
    episodes, settings = source_episodes(joint_space_dataset, "z1", mapping_file, (32, 32))
    convert(episodes, tmp_path / "from_v30", source="t", settings=settings, image_size=(32, 32), progress=False)
    old, new = _read(tmp_path / "from_v21"), _read(tmp_path / "from_v30")
    for key in (layout.STATE_KEY, layout.ACTION_KEY, layout.STATE_MASK_KEY):
        np.testing.assert_allclose(old[key], new[key], atol=1e-6)
    assert sorted(p.relative_to(v21) for p in v21.rglob("*")) == before  # the source is left as it was


def test_image_camera_features_are_read_from_parquet(mapping_file: Path, tmp_path: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egox.dataset_converters.lerobot_robot import source_episodes

    vector = {"dtype": "float32", "shape": (7,), "names": SOURCE_NAMES}
    camera = {"dtype": "image", "shape": (48, 48, 3), "names": ["height", "width", "channels"]}
    features = {"observation.state": vector, "action": vector, "observation.images.front": camera}
    src = tmp_path / "images_src"
    dataset = LeRobotDataset.create("test/images", fps=15, features=features, root=src, use_videos=False)
    state, action = joint_trajectory(0, 6)
    for i in range(6):
        image = np.full((48, 48, 3), 40 * i, dtype=np.uint8)
        dataset.add_frame(
            {"observation.state": state[i], "action": action[i], "observation.images.front": image, "task": "t"}
        )
    dataset.save_episode()
    dataset.finalize()
    episodes, _ = source_episodes(src, "z1", mapping_file, (32, 32))
    frames = list(episodes[0].frames())
    assert [int(f["image"].mean()) for f in frames] == [40 * i for i in range(6)]
    assert all(f["image"].shape == (32, 32, 3) for f in frames)


def test_ee_space_columns_map_directly(joint_space_dataset: Path, tmp_path: Path):
    from lerobot_egox.dataset_converters.lerobot_robot import source_episodes

    # Read the first seven columns as an EE pose already in F_u: xyz + quaternion (w, x, y, z); no model needed.
    mapping = {
        "camera": "observation.images.front",
        "robot_joints": {"columns": SOURCE_NAMES[:6]},
        "ee": {"right": {"state_columns": list(range(7)), "action_columns": SOURCE_NAMES, "format": "xyz_quat"}},
    }
    path = tmp_path / "direct.json"
    path.write_text(json.dumps(mapping))
    episodes, _ = source_episodes(joint_space_dataset, "z1", path, (32, 32))
    frames = list(episodes[1].frames())
    state, action = joint_trajectory(1, 40)
    for k, frame in enumerate(frames):
        s, a = state[2 * k].astype(np.float64), action[2 * k].astype(np.float64)
        np.testing.assert_allclose(frame["state"]["right_ee_pose"][:3, 3], s[:3], atol=1e-6)
        np.testing.assert_allclose(
            frame["state"]["right_ee_pose"][:3, :3], geometry.matrix_from_quat(s[3:7]), atol=1e-6
        )
        np.testing.assert_allclose(frame["action"]["right_ee_pose"][:3, 3], a[:3], atol=1e-6)
        assert frame["state"]["right_ee_keypoints"] is None  # no keypoints without a model


def _first_episode_frames(src: Path, mapping: dict, mapping_file: Path) -> list[dict]:
    from lerobot_egox.dataset_converters.lerobot_robot import source_episodes

    mapping_file.write_text(json.dumps(mapping))
    episodes, _ = source_episodes(src, "z1", mapping_file, (32, 32))
    return list(episodes[0].frames())


def test_nested_feature_names_resolve_like_flat_ones(joint_space_dataset: Path, mapping_file: Path, tmp_path: Path):
    """v2.1 datasets in the wild give ``names`` as ``[[...]]``; the mapping's column names still resolve."""
    import shutil

    src = tmp_path / "nested"
    shutil.copytree(joint_space_dataset, src)
    info = json.loads((src / "meta" / "info.json").read_text())
    for key in ("observation.state", "action"):
        info["features"][key]["names"] = [SOURCE_NAMES]
    (src / "meta" / "info.json").write_text(json.dumps(info))
    nested = _first_episode_frames(src, MAPPING, mapping_file)
    flat = _first_episode_frames(joint_space_dataset, MAPPING, mapping_file)
    for a, b in zip(nested, flat, strict=True):
        np.testing.assert_allclose(a["state"]["right_ee_pose"], b["state"]["right_ee_pose"])
        np.testing.assert_allclose(a["state"]["robot_joints"], b["state"]["robot_joints"])


def test_bare_camera_frame_gets_the_camera_viewing_axis(joint_space_dataset: Path, mapping_file: Path):
    """``"fu_frame": "head"`` resolves to the camera ``head`` and so looks along the camera's -z, as ``camera:head``."""
    bare = _first_episode_frames(joint_space_dataset, {**MAPPING, "fu_frame": "head"}, mapping_file)
    prefixed = _first_episode_frames(joint_space_dataset, MAPPING, mapping_file)
    for a, b in zip(bare, prefixed, strict=True):
        np.testing.assert_allclose(a["state"]["right_ee_pose"], b["state"]["right_ee_pose"], atol=1e-12)


def test_absent_joint_is_stored_masked_and_held_at_its_offset(
    joint_space_dataset: Path, mapping_file: Path, tmp_path: Path
):
    """``null`` in ``columns``: the source lacks the waist; its slot is masked and the model holds it at 0.3 rad."""
    from lerobot_egox.dataset_converters.lerobot_robot import source_episodes

    joints = {**MAPPING["robot_joints"], "columns": [None, *SOURCE_NAMES[1:6]], "offset": [0.3, 0, 0, 0, 0, 0]}
    mapping_file.write_text(json.dumps({**MAPPING, "robot_joints": joints}))
    episodes, settings = source_episodes(joint_space_dataset, "z1", mapping_file, (32, 32))
    convert(episodes[:1], tmp_path / "out", source="t", settings=settings, image_size=(32, 32), progress=False)
    data = _read(tmp_path / "out")
    joints_slot = layout.STATE.offsets["robot_joints"]
    mask, values = data[layout.STATE_MASK_KEY][:, joints_slot], data[layout.STATE_KEY][:, joints_slot]
    assert (mask[:, 0] == 0).all() and (values[:, 0] == 0).all() and mask[:, 1:6].all()
    source_state, _ = joint_trajectory(0, 40)
    for k, pose in enumerate(layout.STATE.split(data[layout.STATE_KEY])["right_ee_pose"]):
        q = np.concatenate([[0.3], source_state[2 * k, 1:6].astype(np.float64)])
        expected = hand_fk(q)
        expected[:3, 3] -= CAMERA_POS
        np.testing.assert_allclose(pose, geometry.pose9_from_transform(expected), atol=2e-5)


def test_normalised_values_map_to_model_units_by_scale_and_offset(joint_space_dataset: Path, mapping_file: Path):
    """A 0..1 value with open = 1 maps to a joint closing over 1.7 rad by scale -1.7, offset 1.7 (docs example)."""
    joints = {**MAPPING["robot_joints"], "scale": [-1.7, 1, 1, 1, 1, 1], "offset": [1.7, 0, 0, 0, 0, 0]}
    frames = _first_episode_frames(joint_space_dataset, {**MAPPING, "robot_joints": joints}, mapping_file)
    source_state, _ = joint_trajectory(0, 40)
    stored = np.array([f["state"]["robot_joints"][0] for f in frames])
    np.testing.assert_allclose(stored, 1.7 - 1.7 * source_state[::2, 0].astype(np.float64))
