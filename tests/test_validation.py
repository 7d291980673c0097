import io
import json
import re
import shutil
import tempfile
from contextlib import redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lerobot_egox import layout
from lerobot_egox.scripts.validate import main as validate_main
from lerobot_egox.validation import validate_dataset

DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
VIDEO_FILE = f"videos/{layout.IMAGE_KEY}/chunk-000/file-000.mp4"
INFO_FILE, STATS_FILE, TASKS_FILE, EGOX_FILE = (
    "meta/info.json",
    "meta/stats.json",
    "meta/tasks.parquet",
    "meta/egox.json",
)
ANY = -1  # an Expected episode or frame that may be any number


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
    fields = {v.field: v.message for v in validate_dataset(root)}
    assert fields["fps"] == "is 30, expected 15"
    assert "so100" in fields["robot_type"]
    assert fields[layout.STATE_KEY] == "dimension names differ from the EgoX layout"
    assert fields["action@g1"] == (
        "per-embodiment statistics missing for g1 (stock delete_episodes and split drop them); "
        f"restore it with `egox-validate --root {root} --repair`"
    )


def test_a_missing_egox_meta_is_derived_from_the_data(two_embodiment_dataset, tmp_path):
    """No stock LeRobot tool copies meta/egox.json; without it the dataset still conforms."""
    root = copy_of(two_embodiment_dataset, tmp_path)
    (root / layout.EGOX_META_FILE).unlink()
    assert validate_dataset(root) == []


def test_per_embodiment_statistics_must_be_those_of_the_data(two_embodiment_dataset, tmp_path):
    """Entries a stock merge carried over from only some inputs (here: counting fewer frames) are stale."""
    root = copy_of(two_embodiment_dataset, tmp_path)
    edit_json(root / STATS_FILE, lambda stats: stats[f"{layout.STATE_KEY}@xarm7"].update(count=[45]))
    (violation,) = validate_dataset(root)
    assert violation.field == f"{layout.STATE_KEY}@xarm7" and violation.repairable
    assert violation.message.startswith("['count'] differ from those of the xarm7 frames in the data")


def test_not_a_dataset(tmp_path):
    (violation,) = validate_dataset(tmp_path)
    assert "not a LeRobotDataset" in violation.message


def test_validation_leaves_the_dataset_untouched(two_embodiment_dataset, tmp_path):
    root = copy_of(two_embodiment_dataset, tmp_path)
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    assert validate_dataset(root) == []
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*")} == before


def test_an_error_only_the_stock_loader_sees_is_reported(two_embodiment_dataset, tmp_path, capsys):
    root = copy_of(two_embodiment_dataset, tmp_path)
    edit_json(root / INFO_FILE, lambda info: info.update(video_files_size_in_mb=0))
    (violation,) = validate_dataset(root)
    assert (violation.file, violation.field) == (str(root), "LeRobotDataset")
    assert "the stock loader fails: ValueError: video_files_size_in_mb must be positive" in violation.message
    assert validate_main(["--root", str(root)]) == 1
    assert "Traceback" not in capsys.readouterr().err


# A generated malformed-input suite: each corruption breaks a copy of the dataset in a way drawn by hypothesis and
# says which violation (file, field, and episode/frame where known) egox-validate must print for it.


@dataclass(frozen=True)
class Expected:
    """A violation line egox-validate must print; ``episode``/``frame`` None when absent, ANY when any number."""

    file: str
    field: str
    episode: int | None = None
    frame: int | None = None
    message: str = ""  # the start of the message

    def pattern(self) -> str:
        where = "".join(
            "" if value is None else (rf"{name} \d+ " if value == ANY else f"{name} {value} ")
            for name, value in (("episode", self.episode), ("frame", self.frame))
        )
        return rf"^{re.escape(self.file)}: {where}field {re.escape(self.field)}: {re.escape(self.message)}"


def edit_json(path, edit):
    value = json.loads(path.read_text())
    edit(value)
    path.write_text(json.dumps(value))


def truncate(path, keep_fraction):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])


def rewrite_data(root, edit):
    """Replace the data file's table by ``edit(table)``."""
    pq.write_table(edit(pq.read_table(root / DATA_FILE)), root / DATA_FILE)


def frame_columns(root):
    table = pq.read_table(root / DATA_FILE, columns=["episode_index", "frame_index"])
    return table.column("episode_index").to_numpy(), table.column("frame_index").to_numpy()


def delete_video(root, draw):
    (root / VIDEO_FILE).unlink()
    return [Expected(VIDEO_FILE, layout.IMAGE_KEY, message="video missing")]


def truncate_video(root, draw):
    truncate(root / VIDEO_FILE, draw(st.floats(0.2, 0.9)))  # the header survives, frames do not
    episodes, frames = frame_columns(root)
    return [Expected(VIDEO_FILE, layout.IMAGE_KEY, int(episodes[-1]), int(frames[-1]), "frame does not decode")]


def overwrite_video_header(root, draw):
    data = (root / VIDEO_FILE).read_bytes()
    size = draw(st.integers(4, 200))
    (root / VIDEO_FILE).write_bytes(bytes([draw(st.integers(0, 255))]) * size + data[size:])
    return [Expected(VIDEO_FILE, layout.IMAGE_KEY, message="video cannot be opened")]


def empty_video(root, draw):
    truncate(root / VIDEO_FILE, 0.0)
    return [Expected(VIDEO_FILE, layout.IMAGE_KEY, message="video empty")]


def delete_meta_episodes(root, draw):
    shutil.rmtree(root / "meta" / "episodes")
    return [Expected("meta/episodes", "meta/episodes")]


def delete_tasks(root, draw):
    (root / TASKS_FILE).unlink()
    return [Expected(TASKS_FILE, TASKS_FILE)]


def drop_rows(root, draw):
    episodes, _ = frame_columns(root)
    rows = draw(st.sets(st.integers(0, len(episodes) - 1), min_size=1, max_size=5))
    keep = np.setdiff1d(np.arange(len(episodes)), sorted(rows))
    rewrite_data(root, lambda table: table.take(pa.array(keep)))
    return [Expected(DATA_FILE, "episode_index", int(episodes[min(rows)]))]


def set_timestamp(root, draw, value):
    """Set one drawn row's timestamp to ``value(old)``; the violation expected there."""
    episodes, frames = frame_columns(root)
    row = draw(st.integers(0, len(episodes) - 1))

    def edit(table):
        timestamps = table.column("timestamp").to_numpy().copy()
        timestamps[row] = value(timestamps[row])
        return table.set_column(table.column_names.index("timestamp"), "timestamp", pa.array(timestamps))

    rewrite_data(root, edit)
    return [Expected(DATA_FILE, "timestamp", int(episodes[row]), int(frames[row]))]


def non_finite_timestamp(root, draw):
    bad = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    return set_timestamp(root, draw, lambda old: bad)


def shifted_timestamp(root, draw):
    offset = draw(st.floats(2e-4, 100.0) | st.floats(-100.0, -2e-4))
    return set_timestamp(root, draw, lambda old: old + offset)


def stretch_video_span(root, draw):
    table = pq.read_table(root / EPISODES_FILE)
    episode = draw(st.integers(0, table.num_rows - 1))
    frames = draw(st.integers(1, 10) | st.integers(-10, -1))
    column = f"videos/{layout.IMAGE_KEY}/to_timestamp"
    stops = table.column(column).to_numpy().copy()
    stops[episode] += frames / layout.FPS
    pq.write_table(table.set_column(table.column_names.index(column), column, pa.array(stops)), root / EPISODES_FILE)
    return [Expected(EPISODES_FILE, column, episode, message="video span")]


def unknown_task_index(root, draw):
    episodes, frames = frame_columns(root)
    row = draw(st.integers(0, len(episodes) - 1))
    task = draw(st.integers(2, 100) | st.integers(-100, -1))  # the dataset has tasks 0 and 1

    def edit(table):
        tasks = table.column("task_index").to_numpy().copy()
        tasks[row] = task
        return table.set_column(table.column_names.index("task_index"), "task_index", pa.array(tasks))

    rewrite_data(root, edit)
    return [Expected(DATA_FILE, "task_index", int(episodes[row]), int(frames[row]))]


def drop_info_field(root, draw):
    field = draw(st.sampled_from(["codebase_version", "fps", "features", "total_frames", "total_tasks", "data_path"]))
    edit_json(root / INFO_FILE, lambda info: info.pop(field))
    return [Expected(INFO_FILE, field, message="is None")]


def miscount(root, draw, field):
    delta = draw(st.integers(-3, 3).filter(bool))
    edit_json(root / INFO_FILE, lambda info: info.update({field: max(0, info[field] + delta)}))
    return [Expected(INFO_FILE, field)]


def miscount_total_frames(root, draw):
    return miscount(root, draw, "total_frames")


def miscount_total_episodes(root, draw):
    return miscount(root, draw, "total_episodes")


def miscount_egox_meta(root, draw):
    meta = json.loads((root / EGOX_FILE).read_text())
    name = draw(st.sampled_from(sorted(meta["episodes"])))
    unit = draw(st.sampled_from(["episodes", "frames"]))
    delta = draw(st.integers(-3, 3).filter(bool))
    edit_json(root / EGOX_FILE, lambda m: m["episodes"][name].update({unit: m["episodes"][name][unit] + delta}))
    return [Expected(EGOX_FILE, f"episodes.{name}.{unit}")]


def _first_number_set(value, number):
    """``value`` (a nested list of numbers) with its first number replaced."""
    if isinstance(value, list):
        return [_first_number_set(value[0], number), *value[1:]]
    return number


def edit_stats(root, draw, edit):
    """Replace one drawn statistic by ``edit(value)``; the violation expected there."""
    stats = json.loads((root / STATS_FILE).read_text())
    key = draw(st.sampled_from(sorted(stats)))
    statistic = draw(st.sampled_from(sorted(stats[key])))
    stats[key][statistic] = edit(stats[key][statistic])
    (root / STATS_FILE).write_text(json.dumps(stats))
    return [Expected(STATS_FILE, f"{key}.{statistic}")]


def stale_embodiment_stats(root, draw):
    stats = json.loads((root / STATS_FILE).read_text())
    key = draw(st.sampled_from(sorted(k for k in stats if "@" in k)))
    statistic = draw(st.sampled_from(["mean", "std", "min", "max", "count"]))
    stats[key][statistic] = _first_number_set(stats[key][statistic], 7)
    (root / STATS_FILE).write_text(json.dumps(stats))
    return [Expected(STATS_FILE, key, message=f"['{statistic}'] differ from those of the")]


def non_finite_stats(root, draw):
    bad = draw(st.sampled_from([float("nan"), float("inf"), float("-inf")]))
    return edit_stats(root, draw, lambda value: _first_number_set(value, bad))


def wrong_length_stats(root, draw):
    longer = draw(st.booleans())
    return edit_stats(root, draw, lambda value: [*value, value[-1]] if longer else value[:-1])


def garble_json(root, draw):
    file = draw(st.sampled_from([INFO_FILE, STATS_FILE, EGOX_FILE]))
    text = (root / file).read_text().rstrip()
    (root / file).write_text(text[: draw(st.integers(0, len(text) - 1))])  # a strict prefix of an object
    return [Expected(file, file)]


def truncate_parquet(root, draw):
    file = draw(st.sampled_from([DATA_FILE, EPISODES_FILE, TASKS_FILE]))
    truncate(root / file, draw(st.floats(0.0, 0.99)))
    return [Expected(file, file)]


CORRUPTIONS = {
    f.__name__: f
    for f in (
        delete_video,
        truncate_video,
        overwrite_video_header,
        empty_video,
        delete_meta_episodes,
        delete_tasks,
        drop_rows,
        non_finite_timestamp,
        shifted_timestamp,
        miscount_total_frames,
        miscount_total_episodes,
        miscount_egox_meta,
        stretch_video_span,
        unknown_task_index,
        drop_info_field,
        non_finite_stats,
        wrong_length_stats,
        stale_embodiment_stats,
        garble_json,
        truncate_parquet,
    )
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
@settings(
    max_examples=4,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(data=st.data())
def test_malformed_datasets_are_refused_naming_file_and_field(two_embodiment_dataset, corruption, data):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "dataset"
        shutil.copytree(two_embodiment_dataset, root)
        expected = CORRUPTIONS[corruption](root, data.draw)
        out = io.StringIO()
        with redirect_stdout(out):
            code = validate_main(["--root", str(root), "--max_report", "0"])
    printed = out.getvalue()
    assert code == 1, printed
    for violation in expected:
        assert re.search(violation.pattern(), printed, re.MULTILINE), f"{violation} not in:\n{printed}"
