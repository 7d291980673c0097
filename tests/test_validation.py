import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lerobot_egox import layout
from lerobot_egox.scripts.validate import main as validate_main
from lerobot_egox.validation import validate_dataset


def copy_of(dataset, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(dataset, root)
    return root


def rewrite_column(root, key, size, edit):
    """Apply ``edit(values, episodes, frames)`` in place to one vector column of every data file."""
    for path in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        table = pq.read_table(path)
        column = table.column(key).combine_chunks()
        values = column.flatten().to_numpy().reshape(-1, size).copy()
        edit(values, table.column("episode_index").to_numpy(), table.column("frame_index").to_numpy())
        new = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), type=column.type.value_type), size)
        pq.write_table(table.set_column(table.column_names.index(key), key, new), path)


def at(episodes, frames, episode, frame):
    return int(np.flatnonzero((episodes == episode) & (frames == frame))[0])


def test_generated_dataset_conforms(two_embodiment_dataset, capsys):
    assert validate_dataset(two_embodiment_dataset) == []
    assert validate_main(["--root", str(two_embodiment_dataset)]) == 0
    assert "conforms" in capsys.readouterr().out


def test_every_kind_of_row_violation_is_located(two_embodiment_dataset, tmp_path, capsys):
    root = copy_of(two_embodiment_dataset, tmp_path)
    left_x = layout.STATE.names.index("left_ee_pose.x")  # xarm7 (episodes 0-1) has no left arm
    right_r00 = layout.STATE.names.index("right_ee_pose.r00")
    joint = layout.STATE.names.index("robot_joints.00")

    def corrupt_state(values, episodes, frames):
        values[at(episodes, frames, 1, 5), left_x] = 0.3  # masked value not zero
        values[at(episodes, frames, 2, 7), joint] = np.nan  # g1 episode
        values[at(episodes, frames, 0, 3), right_r00] = 2.0  # rotation column no longer unit

    def corrupt_mask(values, episodes, frames):
        values[at(episodes, frames, 3, 0), joint] = 0.5

    rewrite_column(root, layout.STATE_KEY, layout.STATE.size, corrupt_state)
    rewrite_column(root, layout.STATE_MASK_KEY, layout.STATE.size, corrupt_mask)
    found = {(v.episode, v.frame, v.field, v.message.split(" (")[0]) for v in validate_dataset(root)}
    assert (1, 5, "observation.state[left_ee_pose.x]", "masked value is not 0") in found
    assert (2, 7, "observation.state[robot_joints.00]", "non-finite value") in found
    assert (0, 3, "observation.state.right_ee_pose", "6D rotation not orthonormal") in found
    assert (3, 0, "observation.state_mask[robot_joints.00]", "mask is not 0/1") in found
    assert len(found) == 4
    assert validate_main(["--root", str(root)]) == 1
    out = capsys.readouterr().out
    assert "episode 1 frame 5 field observation.state[left_ee_pose.x]: masked value is not 0 (0.3" in out
    assert "4 violations" in out


def test_structural_mask_and_embodiment_ids_are_checked(two_embodiment_dataset, tmp_path):
    root = copy_of(two_embodiment_dataset, tmp_path)
    left_x = layout.ACTION.names.index("left_ee_pose.x")

    def claim_left_arm(values, episodes, frames):
        values[at(episodes, frames, 0, 2), left_x] = 1.0

    rewrite_column(root, layout.ACTION_MASK_KEY, layout.ACTION.size, claim_left_arm)
    path = sorted((root / "data").glob("chunk-*/file-*.parquet"))[0]
    table = pq.read_table(path)
    ids = table.column(layout.EMBODIMENT_ID_KEY).to_numpy().copy()
    ids[table.column("episode_index").to_numpy() == 1] = 42
    pq.write_table(
        table.set_column(table.column_names.index(layout.EMBODIMENT_ID_KEY), layout.EMBODIMENT_ID_KEY, pa.array(ids)),
        path,
    )
    violations = validate_dataset(root)
    messages = {(v.episode, v.field, v.message.split(" (")[0]) for v in violations if v.frame in (None, 0, 2)}
    assert (
        0,
        "observation.action_mask[left_ee_pose.x]",
        "valid where the embodiment has no such dimension",
    ) in messages
    assert (1, "observation.embodiment_id", "unknown embodiment id 42") in messages


def test_dataset_level_problems(two_embodiment_dataset, tmp_path):
    root = copy_of(two_embodiment_dataset, tmp_path)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["fps"] = 30
    info["robot_type"] = "so100"
    info["features"][layout.STATE_KEY]["names"] = [f"d{i}" for i in range(layout.STATE.size)]
    info_path.write_text(json.dumps(info))
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    del stats["action@g1"]
    stats_path.write_text(json.dumps(stats))
    (root / layout.EGOX_META_FILE).unlink()
    fields = {v.field: v.message for v in validate_dataset(root)}
    assert fields["fps"] == "is 30, expected 15"
    assert "so100" in fields["robot_type"]
    assert fields[layout.STATE_KEY] == "dimension names differ from the EgoX layout"
    assert "egox-merge" in fields[layout.EGOX_META_FILE]
    assert fields["action@g1"] == "per-embodiment statistics missing for g1"


def test_not_a_dataset(tmp_path):
    (violation,) = validate_dataset(tmp_path)
    assert "not a LeRobotDataset" in violation.message
