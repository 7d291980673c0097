"""Malformed inputs to ``egox-convert`` (egodex, hand_tracking, lerobot): every one is refused with an error that
names the file and the field, nothing is left behind (not under ``--root``, not next to it), and nothing hangs.

Each case starts from a recording that converts (``human_recordings`` / ``robot_recordings``) and breaks one
thing in it; the run must exit 1 (argparse: 2) with the file and ``field <name>`` in its message.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from human_recordings import NUM_FRAMES, write_egodex_episode, write_mp4, write_npz
from robot_recordings import ARM_XML, MAPPING, write_joint_space_dataset, write_v21_copy

from lerobot_egox.scripts.convert import main

SIZE = ["32", "32"]
FIFO_RELEASE_S = 10.0  # a reader still blocked on a FIFO after this long is released (the test then fails)


@pytest.fixture(scope="module")
def robot_source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_joint_space_dataset(tmp_path_factory.mktemp("robot") / "z1_joint_space")


def listing(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


# Opens a FIFO for writing (releasing a reader blocked on it with EOF) every 0.1 s once the delay has passed.
_RELEASE_SCRIPT = """
import os, sys, time
time.sleep(float(sys.argv[1]))
while True:
    try:
        os.close(os.open(sys.argv[2], os.O_WRONLY | os.O_NONBLOCK))
    except OSError:
        pass
    time.sleep(0.1)
"""


@pytest.fixture
def release_fifos() -> Iterator[Callable[[Path], None]]:
    """Register FIFOs that a separate process releases if a reader still waits on them after
    :data:`FIFO_RELEASE_S` (a reader blocked in C code may hold the GIL, so no thread could), so that a missing
    check fails the test instead of hanging it."""
    processes: list[subprocess.Popen] = []

    def register(path: Path) -> None:
        processes.append(subprocess.Popen([sys.executable, "-c", _RELEASE_SCRIPT, str(FIFO_RELEASE_S), str(path)]))

    yield register
    for process in processes:
        process.kill()
        process.wait()


def run_refused(tmp_path: Path, capsys: pytest.CaptureFixture, argv: list[str], exit_code: int = 1) -> str:
    """Run ``egox-convert`` on ``argv`` + ``--root tmp_path/out``; check it fails leaving every path under
    ``tmp_path`` as it was; return its error output."""
    before = listing(tmp_path)
    args = [*argv, "--root", str(tmp_path / "out"), "--image_size", *SIZE, "--no_progress"]
    if exit_code == 2:
        with pytest.raises(SystemExit) as exited:
            main(args)
        code = exited.value.code
    else:
        code = main(args)
    err = capsys.readouterr().err
    assert code == exit_code, err
    assert "Traceback" not in err
    assert listing(tmp_path) == before, "a failed run left files behind"
    return err


def assert_names(err: str, file: Path | str, field: str) -> None:
    assert f"file {file}" in err and f"field {field}" in err, err


# ---- human sources ---------------------------------------------------------------------------------------------


def _npz(tmp_path: Path, **overrides) -> list[str]:
    (tmp_path / "in").mkdir()
    path = write_npz(tmp_path / "in" / "ep.npz", **overrides)
    return ["hand_tracking", "--src", str(path)]


def _scaled(key: str, frame: int) -> Callable[[dict], dict]:
    """A pose whose rotation is scaled by 1.5 at ``frame``: not a rigid transform."""

    def change(arrays: dict) -> dict:
        value = arrays[key].copy()
        value[frame, :3, :3] *= 1.5
        return {key: value}

    return change


def _set(key: str, index: tuple, value: float) -> Callable[[dict], dict]:
    def change(arrays: dict) -> dict:
        array = arrays[key].copy()
        array[index] = value
        return {key: array}

    return change


def _far_right_wrist(arrays: dict) -> dict:
    """Camera and right wrist 2.5e38 m from the origin on opposite sides along the view: each fits float32, their
    difference does not (the left hand is dropped)."""
    camera, wrist = arrays["camera_pose"].copy(), arrays["right_wrist_pose"].copy()
    forward = camera[:, :3, 2]
    camera[:, :3, 3] = -2.5e38 * forward
    wrist[:, :3, 3] = 2.5e38 * forward
    dropped = {key: None for key in ("intrinsics", "left_wrist_pose", "left_keypoints", "left_confidence")}
    return {"camera_pose": camera, "right_wrist_pose": wrist, **dropped}


HAND_TRACKING_CASES = {
    "fps-text": (lambda a: {"fps": np.array("thirty")}, "fps", None),
    "fps-0.01": (lambda a: {"fps": np.array(0.01)}, "fps", None),  # 58,501 EgoX frames from 40
    "fps-1e-9": (lambda a: {"fps": np.array(1e-9)}, "fps", None),  # a 4 TiB allocation
    "fps-inf": (lambda a: {"fps": np.array(np.inf)}, "fps", None),
    "fps-nan": (lambda a: {"fps": np.array(np.nan)}, "fps", None),
    "scaled-camera": (_scaled("camera_pose", 7), "camera_pose", 7),  # the source frame, not the EgoX frame (3)
    "scaled-wrist": (_scaled("right_wrist_pose", 9), "right_wrist_pose", 9),
    "confidence-5": (_set("right_confidence", (4, 3), 5.0), "right_confidence", 4),
    "translation-1e39": (_set("camera_pose", (2, 0, 3), 1e39), "camera_pose", 2),
    "output-beyond-float32": (_far_right_wrist, "right_ee_pose", 0),
    "text-pose": (lambda a: {"camera_pose": np.full((NUM_FRAMES, 4, 4), "a")}, "camera_pose", None),
    "zero-up": (lambda a: {"world_up": np.zeros(3)}, "world_up", None),
}


@pytest.mark.parametrize("case", HAND_TRACKING_CASES)
def test_bad_hand_tracking_values(tmp_path: Path, capsys: pytest.CaptureFixture, case: str):
    from human_recordings import generic_arrays

    change, field, frame = HAND_TRACKING_CASES[case]
    err = run_refused(tmp_path, capsys, _npz(tmp_path, **change(generic_arrays())))
    assert_names(err, tmp_path / "in" / "ep.npz", field)
    if frame is not None:
        assert f"frame {frame}, field {field}" in err


@pytest.mark.parametrize("threshold", ["nan", "2", "inf", "-0.1"])
def test_confidence_threshold_outside_the_unit_interval_is_refused(tmp_path: Path, capsys, threshold: str):
    argv = [*_npz(tmp_path), f"--confidence_threshold={threshold}"]
    assert "--confidence_threshold" in run_refused(tmp_path, capsys, argv, exit_code=2)


@pytest.mark.parametrize("suffix", [".npz", ".h5"])
def test_corrupt_generic_file(tmp_path: Path, capsys, suffix: str):
    path = tmp_path / "in" / f"ep{suffix}"
    path.parent.mkdir()
    path.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    write_mp4(path.with_suffix(".mp4"), NUM_FRAMES)
    err = run_refused(tmp_path, capsys, ["hand_tracking", "--src", str(path)])
    assert f"file {path}" in err and "unreadable" in err


def test_truncated_egodex_hdf5(tmp_path: Path, capsys):
    path = write_egodex_episode(tmp_path / "in" / "cup", 0)
    path.write_bytes(path.read_bytes()[:2000])
    err = run_refused(tmp_path, capsys, ["egodex", "--src", str(tmp_path / "in")])
    assert f"file {path}" in err and "unreadable" in err


def test_egodex_text_attribute_that_is_no_number(tmp_path: Path, capsys):
    path = write_egodex_episode(tmp_path / "in" / "cup", 0)
    with h5py.File(path, "a") as f:
        f.attrs["which_llm_description"] = "two"
    err = run_refused(tmp_path, capsys, ["egodex", "--src", str(tmp_path / "in")])
    assert_names(err, path, "which_llm_description")


@pytest.mark.parametrize("which", ["episode", "video"])
def test_fifo_named_like_an_input_file_does_not_hang(tmp_path: Path, capsys, release_fifos, which: str):
    path = write_egodex_episode(tmp_path / "in" / "cup", 0)
    fifo = path if which == "episode" else path.with_suffix(".mp4")
    fifo.unlink()
    os.mkfifo(fifo)
    release_fifos(fifo)
    err = run_refused(tmp_path, capsys, ["egodex", "--src", str(tmp_path / "in")])
    assert f"file {fifo}" in err and "FIFO" in err


def test_root_under_a_file(tmp_path: Path, capsys):
    argv = _npz(tmp_path)
    (tmp_path / "file").write_text("x")
    before = listing(tmp_path)
    assert main([*argv, "--root", str(tmp_path / "file" / "out"), "--no_progress"]) == 1
    err = capsys.readouterr().err
    assert_names(err, tmp_path / "file" / "out", "--root")
    assert listing(tmp_path) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_root_in_a_read_only_folder(tmp_path: Path, capsys):
    argv = _npz(tmp_path)
    folder = tmp_path / "read_only"
    folder.mkdir(mode=0o555)
    assert main([*argv, "--root", str(folder / "out"), "--no_progress"]) == 1
    assert_names(capsys.readouterr().err, folder / "out", "--root")
    assert list(folder.iterdir()) == []


def test_root_in_missing_folders_leaves_no_folders_after_a_failure(tmp_path: Path, capsys):
    argv = _npz(tmp_path, fps=np.array(0.01))
    before = listing(tmp_path)
    assert main([*argv, "--root", str(tmp_path / "a" / "b" / "out"), "--no_progress"]) == 1
    assert "field fps" in capsys.readouterr().err
    assert listing(tmp_path) == before


# ---- robot sources -----------------------------------------------------------------------------------------------


def _robot(tmp_path: Path, source: Path, mapping: dict | None = None) -> tuple[list[str], Path, Path]:
    """A copy of ``source`` and a mapping file (default :data:`MAPPING`) under ``tmp_path/in``: ``(argv, source
    copy, mapping file)``."""
    src = tmp_path / "in" / "src"
    shutil.copytree(source, src)
    (tmp_path / "in" / "arm.xml").write_text(ARM_XML)
    mapping_file = tmp_path / "in" / "mapping.json"
    mapping_file.write_text(json.dumps(MAPPING if mapping is None else mapping))
    argv = ["lerobot", "--src", str(src), "--embodiment", "z1", "--mapping", str(mapping_file)]
    return argv, src, mapping_file


def _joints(**changes) -> dict:
    return {**MAPPING, "robot_joints": {**MAPPING["robot_joints"], **changes}}


@pytest.mark.parametrize(
    ("mapping", "field", "words"),
    [
        (_joints(offset=1e40), "robot_joints.offset[0]", "float32"),
        (_joints(offset=float("nan")), "robot_joints.offset[0]", "finite"),
        (_joints(scale=[1, 1, 1]), "robot_joints.scale", "3 entries for 6 columns"),
        (_joints(columns=[True, 1, 2, 3, 4, 5]), "robot_joints.columns", "entry 0 (true)"),
        (_joints(columns="waist"), "robot_joints", "must be lists"),
        (_joints(model_joints=["j1", "nope", "j3", "j4", "j5", "j6"]), "robot_joints.model_joints[1]", "no joint"),
        (_joints(model_joints=[[{"joint": "j1", "ratio": "2"}]] * 6), "robot_joints.model_joints[0].ratio", "number"),
        ({**MAPPING, "ee": {"right": {**MAPPING["ee"]["right"], "frame": "site:nope"}}}, "ee.right.frame", "nope"),
        (
            {**MAPPING, "ee": {"right": {"frame": "site:ee", "keypoints": ["site:x", "site:tool_left", "site:ee"]}}},
            "ee.right.keypoints[0]",
            "no site named",
        ),
        ({**MAPPING, "model": "missing.xml"}, "model", "does not exist"),
        ({**MAPPING, "camera": "observation.images.wrist"}, "camera", "['observation.images.front']"),
        ({**MAPPING, "state_key": "observation.velocity"}, "state_key", "'observation.state'"),
        ({**MAPPING, "fu_forward": [0, 0, 0]}, "fu_forward", "zero"),
        ({**MAPPING, "fu_frame": "camera:nope"}, "fu_frame", "no camera named"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_bad_mapping(tmp_path: Path, capsys, robot_source: Path, mapping: dict, field: str, words: str):
    argv, _, mapping_file = _robot(tmp_path, robot_source, mapping)
    err = run_refused(tmp_path, capsys, argv)
    assert_names(err, mapping_file, field)
    assert words in err


def test_mapping_that_is_a_fifo_does_not_hang(tmp_path: Path, capsys, robot_source: Path, release_fifos):
    argv, _, mapping_file = _robot(tmp_path, robot_source)
    mapping_file.unlink()
    os.mkfifo(mapping_file)
    release_fifos(mapping_file)
    err = run_refused(tmp_path, capsys, argv)
    assert f"file {mapping_file}" in err and "FIFO" in err


def test_fifo_among_the_source_files_does_not_hang(tmp_path: Path, capsys, robot_source: Path, release_fifos):
    argv, src, _ = _robot(tmp_path, robot_source)
    stats = src / "meta" / "stats.json"  # read by LeRobot's metadata loader
    stats.unlink()
    os.mkfifo(stats)
    release_fifos(stats)
    err = run_refused(tmp_path, capsys, argv)
    assert f"file {stats}" in err and "FIFO" in err


def _edit_info(src: Path, **changes) -> None:
    path = src / "meta" / "info.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"fps": 0.01}, "fps"),
        ({"fps": 1e-9}, "fps"),
        ({"fps": "thirty"}, "fps"),
        ({"fps": 5}, "fps"),  # in range, but the timestamps and the video say 30
        ({"total_episodes": 1}, "total_episodes"),  # the data and meta/episodes hold 2
    ],
    ids=lambda v: json.dumps(v) if isinstance(v, dict) else v,
)
def test_info_that_disagrees_with_the_data(tmp_path: Path, capsys, robot_source: Path, changes: dict, field: str):
    argv, src, _ = _robot(tmp_path, robot_source)
    _edit_info(src, **changes)
    assert_names(run_refused(tmp_path, capsys, argv), src / "meta" / "info.json", field)


def _edit_episodes(src: Path, change: Callable[[dict], dict]) -> None:
    """Rewrite the first row of the v3.0 ``meta/episodes`` with ``change(row)``."""
    path = next((src / "meta" / "episodes").rglob("*.parquet"))
    rows = pq.read_table(path).to_pylist()
    rows[0] = {**rows[0], **change(rows[0])}
    pq.write_table(pa.Table.from_pylist(rows, schema=pq.read_schema(path)), path)


def test_video_segment_that_disagrees_with_the_length(tmp_path: Path, capsys, robot_source: Path):
    argv, src, _ = _robot(tmp_path, robot_source)
    _edit_episodes(src, lambda ep: {"videos/observation.images.front/to_timestamp": 2 * ep["length"] / 30.0})
    err = run_refused(tmp_path, capsys, argv)
    assert_names(err, src / "meta" / "info.json", "observation.images.front")
    assert "episode 0" in err


def test_non_finite_output_from_the_mapping(tmp_path: Path, capsys, robot_source: Path):
    argv, src, _ = _robot(tmp_path, robot_source, _joints(scale=[3e38] * 6, offset=[3e38] * 6))
    err = run_refused(tmp_path, capsys, argv)
    assert_names(err, src, "robot_joints")
    assert "episode 0" in err and "float32" in err


def test_zero_quaternion_names_the_source_frame(tmp_path: Path, capsys, robot_source: Path):
    """EE poses given as columns: a zero quaternion is refused at its source frame, not the writer's frame."""
    mapping = {
        "camera": "observation.images.front",
        "robot_joints": {"columns": list(range(6))},
        "ee": {"right": {"state_columns": [0, 1, 2, 6, 6, 6, 6], "action_columns": None, "format": "xyz_quat"}},
    }
    argv, src, _ = _robot(tmp_path, robot_source, mapping)
    data = next((src / "data").rglob("*.parquet"))
    table = pq.read_table(data)
    state = np.stack(table["observation.state"].to_numpy(zero_copy_only=False))
    state[6, 6] = 0.0  # source frame 6 = EgoX frame 3
    column = pa.array(list(state.astype(np.float32)), type=table.schema.field("observation.state").type)
    pq.write_table(
        table.set_column(table.schema.get_field_index("observation.state"), "observation.state", column), data
    )
    err = run_refused(tmp_path, capsys, argv)
    assert_names(err, src, "right_ee_pose")
    assert "episode 0, frame 6," in err


# ---- v2.1 robot sources --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def v21_source(robot_source: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_v21_copy(robot_source, tmp_path_factory.mktemp("v21") / "z1_v21")


def test_v21_episode_count_that_disagrees_with_the_videos(tmp_path: Path, capsys, v21_source: Path):
    argv, src, _ = _robot(tmp_path, v21_source)
    next((src / "videos").rglob("episode_000001.mp4")).unlink()
    err = run_refused(tmp_path, capsys, argv)
    assert_names(err, src / "videos", "observation.images.front")
    assert "missing [1]" in err


def test_v21_mapping_is_checked_before_the_copy(tmp_path: Path, capsys, v21_source: Path):
    """A v2.1 source that LeRobot could not convert and a bad mapping: the mapping's error comes first."""
    argv, src, mapping_file = _robot(tmp_path, v21_source, {**MAPPING, "camera": "observation.images.wrist"})
    (src / "meta" / "episodes_stats.jsonl").unlink()
    assert_names(run_refused(tmp_path, capsys, argv), mapping_file, "camera")


def test_v21_failure_after_the_copy_names_the_source_and_removes_the_copy(tmp_path: Path, capsys, v21_source: Path):
    argv, src, _ = _robot(tmp_path, v21_source)
    data = src / "data" / "chunk-000" / "episode_000000.parquet"
    table = pq.read_table(data)
    state = np.stack(table["observation.state"].to_numpy(zero_copy_only=False))
    state[4, 2] = np.nan
    column = pa.array(list(state), type=table.schema.field("observation.state").type)
    pq.write_table(
        table.set_column(table.schema.get_field_index("observation.state"), "observation.state", column), data
    )
    err = run_refused(tmp_path, capsys, argv)  # also: no hidden .out.source-v30* copies next to --root
    assert_names(err, src, "observation.state")
    assert "frame 4," in err
