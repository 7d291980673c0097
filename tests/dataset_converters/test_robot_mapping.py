"""Reading and checking ``egox-convert lerobot`` mapping files: every problem names the mapping file and the field."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from robot_recordings import ARM_XML, MAPPING, SOURCE_NAMES

from lerobot_egox.dataset_converters.robot_mapping import (
    ABSENT,
    ColumnEndEffector,
    FrameEndEffector,
    RobotMapping,
)
from lerobot_egox.errors import EgoXDataError

# The features of the test recording (robot_recordings.write_joint_space_dataset), as meta/info.json lists them.
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [7], "names": SOURCE_NAMES},
    "action": {"dtype": "float32", "shape": [7], "names": SOURCE_NAMES},
    "observation.images.front": {"dtype": "video", "shape": [64, 64, 3], "names": ["height", "width", "channels"]},
}


def _load(tmp_path: Path, mapping: dict) -> RobotMapping:
    (tmp_path / "arm.xml").write_text(ARM_XML)
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps(mapping))
    return RobotMapping.load(path, "z1", FEATURES)


def _group(**changes) -> dict:
    """The test mapping's ``robot_joints`` with ``changes``."""
    return {"robot_joints": {**MAPPING["robot_joints"], **changes}}


def test_a_mapping_resolves_names_to_indices_and_defaults_the_rest(tmp_path: Path):
    mapping = _load(tmp_path, {**MAPPING, **_group(columns=[None, *SOURCE_NAMES[1:5], 5], offset=[0.3, 0, 0, 0, 0, 0])})
    group = mapping.groups["robot_joints"]
    assert group.state_columns.tolist() == [ABSENT, 1, 2, 3, 4, 5]
    assert group.action_columns.tolist() == [ABSENT, 1, 2, 3, 4, 5]  # default: the same columns in the action
    assert group.model_joints == [[(f"j{i}", 1.0, 0.0)] for i in range(1, 7)]
    np.testing.assert_array_equal(group.scale, np.ones(6))
    np.testing.assert_array_equal(group.offset, [0.3, 0, 0, 0, 0, 0])
    assert (mapping.state_key, mapping.action_key, mapping.action_source) == ("observation.state", "action", "action")
    assert mapping.ee == {"right": FrameEndEffector("site:ee", ["site:tool_tip", "site:tool_left", "site:tool_right"])}


def test_mimic_laws_and_uncommanded_columns(tmp_path: Path):
    laws = [["j1", {"joint": "j2", "ratio": -2.0, "offset": 0.1}], {"joint": "j3"}, [], "j4", "j5", "j6"]
    group = _load(tmp_path, {**MAPPING, **_group(model_joints=laws, action_columns=None)}).groups["robot_joints"]
    assert group.model_joints[:4] == [[("j1", 1.0, 0.0), ("j2", -2.0, 0.1)], [("j3", 1.0, 0.0)], [], [("j4", 1.0, 0.0)]]
    assert group.action_columns is None


def test_an_ee_pose_given_by_columns(tmp_path: Path):
    ee = {"right": {"state_columns": [0, 1, 2, 3, 4, 5, 6], "format": "xyz_quat"}}
    mapping = _load(tmp_path, {"camera": "observation.images.front", "robot_joints": {"columns": [0] * 6}, "ee": ee})
    entry = mapping.ee["right"]
    assert isinstance(entry, ColumnEndEffector) and entry.format == "xyz_quat" and entry.action is None
    assert entry.state.tolist() == list(range(7)) and mapping.model is None


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        (
            {"robot_joints": {"columns": ["waist", "nope", 2, 3, 4, 5]}},
            "robot_joints.columns",
            "no column named 'nope'",
        ),
        ({"robot_joints": {"columns": SOURCE_NAMES[:5]}}, "robot_joints.columns", "5 columns, but z1 has 6"),
        ({"camera": "observation.images.missing"}, "camera", "its cameras are ['observation.images.front']"),
        ({"camera": None}, "camera", "its cameras are ['observation.images.front']"),
        ({"ee": {"right": {"frame": "site:ee", "keypoints": ["site:tool_tip"]}}}, "ee.right.keypoints", "3 frames"),
        ({"ee": {"right": {"frame": "site:ee", "keypoints": ["site:a", 7, "site:b"]}}}, "ee.right.keypoints[1]", "7"),
        ({"ee": {"right": 5}}, "ee.right", "must be a JSON object"),
        ({"ee": {"middle": {"frame": "site:ee"}}}, "ee", "unknown keys ['middle']; known: ['left', 'right']"),
        ({"ee": {}}, "ee.right", "z1 has a right end effector: map it"),
        ({"body_joints": {"columns": ["waist"]}}, "body_joints", "one model joint per column"),
        ({"body_joints": {"columns": [None], "model_joints": ["j1"]}}, "body_joints.columns", "cannot be absent"),
        ({"camera": 5}, "camera", "must be a string, got 5"),
        ({"action_source": "next"}, "action_source", "next"),
        ({"fu_forward": [1, 0]}, "fu_forward", "must be 3 numbers"),
        ({"fu_forward": [1, "0", 0]}, "fu_forward[1]", "must be a finite number"),
        ({"fu_frame": "camera:head", "model": None}, "fu_frame", "needs a 'model'"),
        (_group(model_joints=[[{"ratio": 2.0}]] * 6), "robot_joints.model_joints[0]", "`joint`"),
        (_group(model_joints=[5] * 6), "robot_joints.model_joints[0]", "5 is not a joint name"),
        (_group(model_joints=[[{"joint": "j1", "ratio": True}]] * 6), "robot_joints.model_joints[0].ratio", "finite"),
        (_group(model_joints=[[{"joint": "j1", "gain": 2}]] * 6), "robot_joints.model_joints[0]", "['gain']; known"),
        (_group(columns="waist"), "robot_joints.columns", "must be lists"),
        (_group(action_columns=[0, 1]), "robot_joints.action_columns", "2 entries for 6 columns"),
        (_group(scale=[1, 1, 1]), "robot_joints.scale", "3 entries for 6 columns"),
        (_group(offset=1e40), "robot_joints.offset[0]", "float32"),
        ({"colour": "red"}, None, "unknown keys ['colour']; known: ['action_key', 'action_source', 'body_joints'"),
    ],
)
def test_bad_mappings_name_the_file_and_the_field(tmp_path: Path, change: dict, field: str | None, words: str):
    with pytest.raises(EgoXDataError) as err:
        _load(tmp_path, {**MAPPING, **change})
    assert err.value.field == field and err.value.file == str(tmp_path / "mapping.json")
    assert words in err.value.reason and "\n" not in str(err.value)


@pytest.mark.parametrize(("text", "words"), [("[1, 2]", "must be a JSON object"), ("{nope", "not UTF-8 JSON")])
def test_a_file_that_is_no_mapping_names_the_file(tmp_path: Path, text: str, words: str):
    (tmp_path / "mapping.json").write_text(text)
    with pytest.raises(EgoXDataError, match=words) as err:
        RobotMapping.load(tmp_path / "mapping.json", "z1", FEATURES)
    assert err.value.file == str(tmp_path / "mapping.json") and err.value.field is None
