"""Checking a dataset on disk: the stock ``LeRobotDataset`` can load it, and it keeps the EgoX contract.

Every violation names the file, the episode and frame where known, and the field. The checks, in order:

1. the meta files exist and parse (``meta/info.json``, ``meta/stats.json``, ``meta/egox.json``,
   ``meta/tasks.parquet``, ``meta/episodes/``) and ``meta/info.json`` has the fields LeRobot reads;
2. counts agree: ``info.json`` totals, ``meta/episodes`` rows and ranges, the data parquet rows, ``meta/egox.json``;
3. data rows are in episode order with finite timestamps that follow the fps;
4. every video file referenced by ``meta/episodes`` exists and decodes at each episode's first and last frame;
5. statistics are finite and shaped like their feature, and the per-embodiment ones equal those of the data;
6. the EgoX contract, row by row (masks, masked zeros, finiteness, rotations, embodiment ids);
7. when all of that passes, the stock ``LeRobotDataset`` loads the dataset and reads its first and last frame;
   any exception it raises is reported, so nothing this module misses reaches a training run.

``meta/egox.json`` may be missing (stock LeRobot tools drop it): its facts are then taken from the data. A
violation that :mod:`lerobot_egox.repair` fixes (per-embodiment statistics or ``meta/egox.json`` that a stock tool
dropped or left stale) is marked ``repairable`` and its message names the repair command.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from lerobot_egox import geometry, layout
from lerobot_egox.egox_meta import INFO_FILE, EpisodeCounts, embodiment_counts, image_size
from lerobot_egox.embodiments import EMBODIMENTS, embodiment_by_id
from lerobot_egox.statistics import REPAIR_COMMAND, embodiment_stats, vector_column

ROTATION_TOLERANCE = 1e-3
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobotDataset's default ``tolerance_s`` for timestamps and decoded video frames
VIDEO_SPAN_TOLERANCE_FRAMES = 0.5  # an episode's video span may differ from length / fps by under half a frame
MAX_MESSAGE_CHARS = 300  # an exception's message is cut to its first line and this many characters

STATS_FILE = "meta/stats.json"
TASKS_FILE = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
CODEBASE_VERSION = "v3.0"
INFO_FIELDS = {
    "codebase_version": str,
    "fps": int,
    "features": dict,
    "total_episodes": int,
    "total_frames": int,
    "total_tasks": int,
    "data_path": str,
}
EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
FRAME_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
REQUIRED_STATS = ("mean", "std", "min", "max")
VISUAL_DTYPES = ("video", "image")
# Per-embodiment statistics agree with the data when within these of the recomputed ones (float64 sums in
# another order, and a JSON round trip).
STATS_RTOL = 1e-5
STATS_ATOL = 1e-6


@dataclass(frozen=True)
class Violation:
    """One breach of the contract. ``episode``/``frame`` are None for dataset-level problems; ``repairable`` when
    :func:`lerobot_egox.repair.repair_dataset` fixes it."""

    field: str
    message: str
    episode: int | None = None
    frame: int | None = None
    file: str | None = None
    repairable: bool = False

    def __str__(self) -> str:
        where = [f"{k} {v}" for k, v in (("episode", self.episode), ("frame", self.frame)) if v is not None]
        location = f"{self.file}: " if self.file else ""
        return f"{location}{' '.join(where) + ' ' if where else ''}field {self.field}: {self.message}"


def describe_error(error: BaseException) -> str:
    """An exception as one short line: its type and the first line of its message."""
    lines = str(error).strip().splitlines()
    text = f"{type(error).__name__}: {lines[0] if lines else ''}"
    return text if len(text) <= MAX_MESSAGE_CHARS else text[: MAX_MESSAGE_CHARS - 3] + "..."


def _repairable(field: str, message: str, root: Path, file: str) -> Violation:
    """A violation that restoring the derived metadata fixes, its message naming the command that does it."""
    command = REPAIR_COMMAND.format(root=root)
    return Violation(field, f"{message}; restore it with `{command}`", file=file, repairable=True)


def _episode_ranges(episodes: np.ndarray) -> str:
    """``[0, 1, 2, 5]`` as ``"0-2, 5"``."""
    runs: list[list[int]] = []
    for episode in sorted(int(e) for e in episodes):
        if runs and episode == runs[-1][1] + 1:
            runs[-1][1] = episode
        else:
            runs.append([episode, episode])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


# Reading the meta files ------------------------------------------------------------------------------------------


def _read_json(root: Path, file: str, found: list[Violation], missing: str = "missing") -> dict | None:
    """The JSON object in ``root / file``, or None after recording why it cannot be read."""
    path = root / file
    if not path.is_file():
        found.append(Violation(file, missing, file=file))
        return None
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        found.append(Violation(file, f"cannot be read as JSON ({describe_error(err)})", file=file))
        return None
    if not isinstance(value, dict):
        found.append(Violation(file, f"holds a JSON {type(value).__name__}, expected an object", file=file))
        return None
    return value


def _read_parquet(root: Path, file: str, found: list[Violation], columns: tuple[str, ...]) -> pa.Table | None:
    """The table in ``root / file`` with at least ``columns``, or None after recording why not."""
    try:
        table = pq.read_table(root / file)
    except (OSError, pa.ArrowException) as err:
        found.append(Violation(file, f"cannot be read as parquet ({describe_error(err)})", file=file))
        return None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        found.append(Violation(",".join(missing), "columns missing", file=file))
        return None
    return table


def _check_info_fields(info: dict) -> Iterator[Violation]:
    """The fields of ``meta/info.json`` that LeRobot needs to locate anything else."""
    for key, kind in INFO_FIELDS.items():
        value = info.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            yield Violation(key, f"is {value!r}, expected a JSON {kind.__name__}", file=INFO_FILE)
        elif kind is int and value < 0:
            yield Violation(key, f"is {value}, expected a count >= 0", file=INFO_FILE)
    if info.get("codebase_version") != CODEBASE_VERSION:
        yield Violation(
            "codebase_version",
            f"is {info.get('codebase_version')!r}; this LeRobot reads {CODEBASE_VERSION!r} (convert with "
            "python -m lerobot.datasets.v30.convert_dataset_v21_to_v30)",
            file=INFO_FILE,
        )
    features = info.get("features")
    if not isinstance(features, dict):
        return
    for key, spec in features.items():
        shape = spec.get("shape") if isinstance(spec, dict) else None
        if not isinstance(shape, list) or not all(isinstance(n, int) and n > 0 for n in shape):
            yield Violation(key, f"feature shape is {shape!r}, expected a list of sizes", file=INFO_FILE)
        elif spec.get("dtype") in VISUAL_DTYPES and len(shape) != 3:
            yield Violation(key, f"shape {shape}, expected (height, width, channels)", file=INFO_FILE)
    templates = {"data_path": {}}
    if any(isinstance(spec, dict) and spec.get("dtype") == "video" for spec in features.values()):
        templates["video_path"] = {"video_key": layout.IMAGE_KEY}
    for key, extra in templates.items():
        template = info.get(key)
        if not isinstance(template, str):
            if key != "data_path":  # already reported with the other fields
                yield Violation(key, f"is {template!r}, expected a path template for the videos", file=INFO_FILE)
            continue
        try:
            template.format(chunk_index=0, file_index=0, **extra)
        except (KeyError, IndexError, ValueError) as err:
            yield Violation(key, f"is {template!r}, not a path template ({describe_error(err)})", file=INFO_FILE)


# The EgoX contract in meta/info.json and meta/egox.json ----------------------------------------------------------


def _check_info(info: dict) -> Iterator[Violation]:
    file = INFO_FILE
    if info.get("robot_type") != layout.ROBOT_TYPE:
        yield Violation("robot_type", f"is {info.get('robot_type')!r}, expected {layout.ROBOT_TYPE!r}", file=file)
    if info.get("fps") != layout.FPS:
        yield Violation("fps", f"is {info.get('fps')}, expected {layout.FPS}", file=file)
    features = info["features"]
    image_shape = tuple(features.get(layout.IMAGE_KEY, {}).get("shape", ()))
    size = image_size(info)
    expected = layout.features(size)
    for key, spec in expected.items():
        if key not in features:
            yield Violation(key, "feature missing", file=file)
            continue
        actual = features[key]
        dtypes = VISUAL_DTYPES if key == layout.IMAGE_KEY else (spec["dtype"],)
        if actual.get("dtype") not in dtypes:
            yield Violation(key, f"dtype {actual.get('dtype')!r}, expected {' or '.join(dtypes)}", file=file)
        if tuple(actual.get("shape", ())) != tuple(spec["shape"]):
            yield Violation(key, f"shape {actual.get('shape')}, expected {list(spec['shape'])}", file=file)
        if list(actual.get("names") or []) != list(spec["names"]):
            yield Violation(key, "dimension names differ from the EgoX layout", file=file)
    if len(image_shape) == 3 and image_shape[2] != 3:
        yield Violation(layout.IMAGE_KEY, f"shape {list(image_shape)} is not RGB (H, W, 3)", file=file)
    video_info = features.get(layout.IMAGE_KEY, {}).get("info") or {}
    for axis, pixels in (("height", size[0]), ("width", size[1])):
        stored = video_info.get(f"video.{axis}")
        if stored is not None and stored != pixels:
            yield Violation(layout.IMAGE_KEY, f"video {axis} {stored} differs from feature shape {pixels}", file=file)
    extra = sorted(set(features) - set(expected) - set(FRAME_COLUMNS))
    if extra:
        yield Violation("features", f"features outside the EgoX layout {extra} (they prevent merging)", file=file)


def _check_egox_meta(meta: dict, info: dict, counts: EpisodeCounts, root: Path) -> Iterator[Violation]:
    """``meta/egox.json`` against the layout, ``meta/info.json`` and the per-embodiment ``counts`` in the data.
    Everything but its schema and layout is derived from the data, so those two alone are not repairable."""
    file = layout.EGOX_META_FILE
    if meta.get("egox_schema") != layout.SCHEMA_VERSION:
        yield Violation("egox_schema", f"is {meta.get('egox_schema')}, expected {layout.SCHEMA_VERSION}", file=file)
    if meta.get("layout") != layout.layout_description():
        yield Violation("layout", "slot layout differs from this version of EgoX", file=file)
    size = list(image_size(info))
    if meta.get("image_size") != size:
        yield _repairable("image_size", f"{meta.get('image_size')} differs from the image feature {size}", root, file)
    if meta.get("fps") != layout.FPS:
        yield _repairable("fps", f"is {meta.get('fps')}, expected {layout.FPS}", root, file)
    if not isinstance(meta.get("sources"), list):
        yield _repairable("sources", f"is {meta.get('sources')!r}, expected a list of sources", root, file)
    embodiments = meta.get("embodiments")
    if not isinstance(embodiments, dict) or sorted(embodiments) != sorted(counts):
        described = sorted(embodiments) if isinstance(embodiments, dict) else embodiments
        yield _repairable("embodiments", f"describes {described!r}; the data holds {sorted(counts)}", root, file)
    episodes = meta.get("episodes")
    if not isinstance(episodes, dict):
        yield _repairable("episodes", f"is {episodes!r}, expected an object by embodiment name", root, file)
        return
    for name in sorted(set(episodes) | set(counts)):
        actual = counts.get(name, {"episodes": 0, "frames": 0})
        stored = episodes.get(name) if isinstance(episodes.get(name), dict) else {}
        for unit in ("episodes", "frames"):
            if stored.get(unit) != actual[unit]:
                message = f"is {stored.get(unit)!r}; the data holds {actual[unit]} {unit} of {name}"
                yield _repairable(f"episodes.{name}.{unit}", message, root, file)


def _read_egox_meta(root: Path, found: list[Violation]) -> dict | None:
    """``meta/egox.json`` when present and readable; None when missing (its facts come from the data) or after
    recording why it cannot be read."""
    if not (root / layout.EGOX_META_FILE).is_file():
        return None
    unreadable: list[Violation] = []
    meta = _read_json(root, layout.EGOX_META_FILE, unreadable)
    found.extend(_repairable(v.field, v.message, root, layout.EGOX_META_FILE) for v in unreadable)
    return meta


# meta/tasks.parquet and meta/episodes ----------------------------------------------------------------------------


def _read_tasks(root: Path, info: dict, found: list[Violation]) -> int | None:
    """The number of tasks in ``meta/tasks.parquet``, after checking it against ``total_tasks``."""
    if not (root / TASKS_FILE).is_file():
        found.append(Violation(TASKS_FILE, "missing", file=TASKS_FILE))
        return None
    table = _read_parquet(root, TASKS_FILE, found, ("task_index", "task"))
    if table is None:
        return None
    indices = table.column("task_index").to_numpy()
    if not np.array_equal(np.sort(indices), np.arange(len(indices))):
        found.append(Violation("task_index", f"is {indices.tolist()}, expected 0..{len(indices) - 1}", file=TASKS_FILE))
    if len(indices) != info["total_tasks"]:
        found.append(
            Violation("total_tasks", f"is {info['total_tasks']}; {TASKS_FILE} has {len(indices)}", file=INFO_FILE)
        )
    return len(indices)


@dataclass
class _Episodes:
    """The columns of ``meta/episodes`` that locate each episode's rows and video frames, by episode index."""

    columns: dict[str, np.ndarray]
    files: np.ndarray  # the meta/episodes file each row came from

    def __getitem__(self, key: str) -> np.ndarray:
        return self.columns[key]

    def __len__(self) -> int:
        return len(self.files)


def _read_episodes(root: Path, info: dict, found: list[Violation]) -> _Episodes | None:
    """Every ``meta/episodes`` file, concatenated, after checking the episode ranges and the totals."""
    paths = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not paths:
        found.append(Violation(EPISODES_DIR, "missing: no parquet files", file=EPISODES_DIR))
        return None
    video_keys = [k for k, spec in info["features"].items() if spec.get("dtype") == "video"]
    needed = (*EPISODE_COLUMNS, *(f"videos/{key}/{column}" for key in video_keys for column in VIDEO_COLUMNS))
    columns: dict[str, list[np.ndarray]] = {c: [] for c in needed}
    files: list[str] = []
    for path in paths:
        file = str(path.relative_to(root))
        table = _read_parquet(root, file, found, needed)
        if table is None:
            return None
        for column in needed:
            columns[column].append(table.column(column).to_numpy())
        files += [file] * table.num_rows
    episodes = _Episodes({c: np.concatenate(parts) for c, parts in columns.items()}, np.array(files))
    found.extend(_check_episode_ranges(root, info, episodes, video_keys))
    in_order = len(episodes) > 0 and np.array_equal(episodes["episode_index"], np.arange(len(episodes)))
    return episodes if in_order else None  # the later checks look episodes up by row


def _check_episode_ranges(root: Path, info: dict, episodes: _Episodes, video_keys: list[str]) -> Iterator[Violation]:
    count = len(episodes)
    if count == 0:
        yield Violation(EPISODES_DIR, "holds no episodes", file=EPISODES_DIR)
    if count != info["total_episodes"]:
        yield Violation("total_episodes", f"is {info['total_episodes']}; {EPISODES_DIR} has {count}", file=INFO_FILE)
    length, start, stop = episodes["length"], episodes["dataset_from_index"], episodes["dataset_to_index"]
    if int(length.sum()) != info["total_frames"]:
        yield Violation(
            "total_frames",
            f"is {info['total_frames']}; the episodes in {EPISODES_DIR} hold {int(length.sum())}",
            file=INFO_FILE,
        )
    expected_start = np.concatenate([[0], np.cumsum(length)[:-1]])
    for row in range(count):
        file, episode = str(episodes.files[row]), int(episodes["episode_index"][row])
        if episode != row:
            yield Violation(
                "episode_index", f"is {episode} in row {row}; episodes must be 0, 1, 2, ...", row, None, file
            )
            continue
        if length[row] < 1:
            yield Violation("length", f"is {length[row]}, expected at least 1 frame", episode, None, file)
        if start[row] != expected_start[row] or stop[row] - start[row] != length[row]:
            yield Violation(
                "dataset_from_index",
                f"rows [{start[row]}, {stop[row]}) do not follow the previous episode with {length[row]} frames "
                f"(expected [{expected_start[row]}, {expected_start[row] + length[row]}))",
                episode,
                None,
                file,
            )
        data_file = info["data_path"].format(
            chunk_index=int(episodes["data/chunk_index"][row]), file_index=int(episodes["data/file_index"][row])
        )
        if not (root / data_file).is_file():
            yield Violation("data/file_index", f"names {data_file}, which does not exist", episode, None, file)
        for key in video_keys:
            span = episodes[f"videos/{key}/to_timestamp"][row] - episodes[f"videos/{key}/from_timestamp"][row]
            if not abs(span * info["fps"] - length[row]) < VIDEO_SPAN_TOLERANCE_FRAMES:
                yield Violation(
                    f"videos/{key}/to_timestamp",
                    f"video span {span:.4f} s holds {span * info['fps']:.2f} frames at {info['fps']} fps, "
                    f"the episode has {length[row]}",
                    episode,
                    None,
                    file,
                )


# Data parquet files ----------------------------------------------------------------------------------------------


@dataclass
class _DataFile:
    file: str
    table: pa.Table
    first_row: int  # position of its first row in the concatenation of all data files, as LeRobot reads them


def _vector_column_problem(table: pa.Table, key: str, size: int) -> str | None:
    kind = table.schema.field(key).type
    if pa.types.is_fixed_size_list(kind) and kind.list_size == size:
        return None
    if pa.types.is_list(kind) or pa.types.is_large_list(kind):
        lengths = pc.list_value_length(table.column(key)).to_numpy(zero_copy_only=False)
        if (lengths == size).all():
            return None
    return f"stored as {kind}, expected {size} floats per row"


def _read_data(root: Path, found: list[Violation]) -> list[_DataFile]:
    """Every data parquet file with the frame and EgoX columns, in the order LeRobot concatenates them."""
    paths = sorted((root / DATA_DIR).glob("*/*.parquet"))
    if not paths:
        found.append(Violation(DATA_DIR, "no parquet files under data/", file=DATA_DIR))
        return []
    columns = (*FRAME_COLUMNS, *layout.VECTORS, *layout.MASK_KEYS.values(), layout.EMBODIMENT_ID_KEY)
    files, first_row = [], 0
    for path in paths:
        file = str(path.relative_to(root))
        table = _read_parquet(root, file, found, columns)
        if table is None:
            return []
        sizes = {key: vector.size for key, vector in layout.VECTORS.items()}
        sizes |= {layout.MASK_KEYS[key]: size for key, size in sizes.items()}
        problems = [(key, _vector_column_problem(table, key, size)) for key, size in sizes.items()]
        for key, problem in problems:
            if problem:
                found.append(Violation(key, problem, file=file))
        if any(problem for _, problem in problems):
            return []
        files.append(_DataFile(file, table, first_row))
        first_row += table.num_rows
    return files


def _check_rows_against_episodes(
    data: list[_DataFile], episodes: _Episodes, info: dict, num_tasks: int | None
) -> Iterator[Violation]:
    """Each episode's rows where ``meta/episodes`` says, in frame order, with timestamps that follow the fps."""
    fps, known = info["fps"], len(episodes)
    for data_file in data:
        table, file = data_file.table, data_file.file
        episode_ids = table.column("episode_index").to_numpy()
        frames = table.column("frame_index").to_numpy()
        timestamps = table.column("timestamp").to_numpy().astype(np.float64)
        positions = data_file.first_row + np.arange(table.num_rows)
        for row in np.flatnonzero(~np.isfinite(timestamps)):
            yield Violation("timestamp", f"is {timestamps[row]}", int(episode_ids[row]), int(frames[row]), file)
        off = np.isfinite(timestamps) & (np.abs(timestamps - frames / fps) > TIMESTAMP_TOLERANCE_S)
        for row in np.flatnonzero(off):
            yield Violation(
                "timestamp",
                f"is {timestamps[row]:.6f} s, expected frame_index / fps = {frames[row] / fps:.6f} s",
                int(episode_ids[row]),
                int(frames[row]),
                file,
            )
        if num_tasks is not None:
            tasks = table.column("task_index").to_numpy()
            for row in np.flatnonzero((tasks < 0) | (tasks >= num_tasks)):
                yield Violation(
                    "task_index",
                    f"is {tasks[row]}; {TASKS_FILE} has {num_tasks} tasks",
                    int(episode_ids[row]),
                    int(frames[row]),
                    file,
                )
        unknown = np.unique(episode_ids[(episode_ids < 0) | (episode_ids >= known)])
        if len(unknown):
            yield Violation(
                "episode_index", f"episodes {_episode_ranges(unknown)} are not in {EPISODES_DIR}", file=file
            )
        for episode in np.unique(episode_ids[(episode_ids >= 0) & (episode_ids < known)]):
            yield from _check_episode_rows(data_file, int(episode), episodes, info, episode_ids, positions)
    present = np.unique(np.concatenate([d.table.column("episode_index").to_numpy() for d in data]))
    absent = np.setdiff1d(episodes["episode_index"], present)
    if len(absent):
        yield Violation(
            "episode_index", f"episodes {_episode_ranges(absent)} of {EPISODES_DIR} have no data rows", file=DATA_DIR
        )


def _check_episode_rows(
    data_file: _DataFile,
    episode: int,
    episodes: _Episodes,
    info: dict,
    episode_ids: np.ndarray,
    positions: np.ndarray,
) -> Iterator[Violation]:
    table, file = data_file.table, data_file.file
    expected_file = info["data_path"].format(
        chunk_index=int(episodes["data/chunk_index"][episode]), file_index=int(episodes["data/file_index"][episode])
    )
    if file != expected_file:
        yield Violation(
            "episode_index", f"rows are in {file}; {EPISODES_DIR} names {expected_file}", episode, None, file
        )
        return
    rows = np.flatnonzero(episode_ids == episode)
    length, start = int(episodes["length"][episode]), int(episodes["dataset_from_index"][episode])
    if len(rows) != length:
        yield Violation("episode_index", f"{len(rows)} rows, {EPISODES_DIR} says {length} frames", episode, None, file)
        return
    frames = table.column("frame_index").to_numpy()[rows]
    if not np.array_equal(frames, np.arange(length)):
        bad = int(np.flatnonzero(frames != np.arange(length))[0])
        yield Violation(
            "frame_index", f"is {frames[bad]} in row {bad} of the episode, expected {bad}", episode, bad, file
        )
        return
    index = table.column("index").to_numpy()[rows]
    expected = start + np.arange(length)
    for name, values in (("index", index), ("row position", positions[rows])):
        if not np.array_equal(values, expected):
            bad = int(np.flatnonzero(values != expected)[0])
            field = "index" if name == "index" else "episode_index"
            yield Violation(
                field,
                f"{name} {values[bad]}, expected dataset_from_index + frame_index = {expected[bad]}",
                episode,
                bad,
                file,
            )


# Videos and statistics -------------------------------------------------------------------------------------------


@contextmanager
def _captured_libav_messages() -> Iterator[list[tuple[int, str, str]]]:
    """libav's log lines ``(level, name, message)`` while decoding, kept for the report instead of printed."""
    previous = av.logging.get_level()
    av.logging.set_level(av.logging.ERROR)
    try:
        with av.logging.Capture() as messages:
            yield messages
    finally:
        av.logging.set_level(previous)


def _with_libav_message(error: str, messages: list[tuple[int, str, str]]) -> str:
    """``error`` with libav's last log line, unless PyAV's message already carries it."""
    last = messages[-1][2].strip() if messages else ""
    return f"{error}; libav: {last}" if last and last not in error else error


def _video_problem(path: Path) -> str | None:
    """Why ``path`` cannot be opened as a video with a video stream, or None."""
    with _captured_libav_messages() as messages:
        try:
            with av.open(str(path)) as container:
                if not container.streams.video:
                    return "has no video stream"
        except Exception as err:  # any failure to open is a file LeRobot cannot read
            return f"cannot be opened ({_with_libav_message(describe_error(err), messages)})"
    return None


def _frame_problem(path: Path, timestamp: float, height: int, width: int) -> str | None:
    """Why the frame at ``timestamp`` cannot be read as LeRobot reads it (pyav, its tolerance), or None."""
    from lerobot.datasets.video_utils import decode_video_frames_pyav

    with _captured_libav_messages() as messages:
        try:
            decoded = decode_video_frames_pyav(path, [timestamp], TIMESTAMP_TOLERANCE_S, return_uint8=True)
        except Exception as err:  # every decoding failure is a frame LeRobot cannot read
            return f"frame does not decode ({_with_libav_message(describe_error(err), messages)})"
    if tuple(decoded.shape[-2:]) != (height, width):
        return f"decoded frame is {tuple(decoded.shape[-2:])}, feature shape is {(height, width)}"
    return None


def _check_videos(root: Path, info: dict, episodes: _Episodes) -> Iterator[Violation]:
    """Every video file exists and decodes, with the feature's size, at each episode's first and last frame."""
    fps = info["fps"]
    for key, spec in info["features"].items():
        if spec.get("dtype") != "video":
            continue
        height, width = spec["shape"][:2]
        locations: dict[str, list[int]] = {}
        for episode in range(len(episodes)):
            video = info["video_path"].format(
                video_key=key,
                chunk_index=int(episodes[f"videos/{key}/chunk_index"][episode]),
                file_index=int(episodes[f"videos/{key}/file_index"][episode]),
            )
            locations.setdefault(video, []).append(episode)
        for video, in_file in locations.items():
            path = root / video
            needed = f"episodes {_episode_ranges(in_file)} need it"
            if not path.is_file() or path.stat().st_size == 0:
                yield Violation(key, f"video {'empty' if path.is_file() else 'missing'}; {needed}", file=video)
                continue
            problem = _video_problem(path)
            if problem:
                yield Violation(key, f"video {problem}; {needed}", file=video)
                continue
            for episode in in_file:
                start = float(episodes[f"videos/{key}/from_timestamp"][episode])
                for frame in sorted({0, int(episodes["length"][episode]) - 1}):
                    problem = _frame_problem(path, start + frame / fps, height, width)
                    if problem:
                        yield Violation(key, problem, episode, frame, video)


def _stats_shape(spec: dict, statistic: str) -> tuple[int, ...]:
    if statistic == "count":
        return (1,)
    if spec.get("dtype") in VISUAL_DTYPES:
        return (int(spec["shape"][-1]), 1, 1)
    return tuple(int(n) for n in spec["shape"])


def _entry_problems(key: str, entry: object, spec: dict) -> Iterator[tuple[str, str]]:
    """``(field, message)`` for every statistic of one ``meta/stats.json`` entry that is not a finite array shaped
    like the feature ``spec``."""
    if not isinstance(entry, dict):
        yield key, f"is {type(entry).__name__}, expected an object of statistics"
        return
    names = spec.get("names") if isinstance(spec.get("names"), list) else None
    for statistic, value in entry.items():
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            yield f"{key}.{statistic}", "is not an array of numbers"
            continue
        expected = _stats_shape(spec, statistic)
        if array.shape != expected:
            yield f"{key}.{statistic}", f"shape {array.shape}, expected {expected}"
            continue
        bad = np.flatnonzero(~np.isfinite(array.reshape(-1)))
        if len(bad):
            dims = [names[i] if names and len(names) == array.size else i for i in bad[:5]]
            more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
            yield f"{key}.{statistic}", f"non-finite at dimensions {dims}{more}"


def _differing_stats(stored: dict, derived: dict[str, np.ndarray]) -> list[str]:
    """The statistics of a per-embodiment entry that differ from those recomputed from the data."""
    return [
        statistic
        for statistic, value in derived.items()
        if statistic not in stored
        or not np.allclose(np.asarray(stored[statistic], np.float64), value, rtol=STATS_RTOL, atol=STATS_ATOL)
    ]


def _check_stats(
    stats: dict, features: dict, derived: dict[str, dict[str, np.ndarray]], compare: bool, root: Path
) -> Iterator[Violation]:
    """Statistics of every feature finite and shaped like the feature; the EgoX vectors' entries present; and the
    per-embodiment entries those of the data: ``derived`` holds them recomputed from the data, compared with the
    stored ones when ``compare`` (the rows keep the contract, so the recomputed ones mean something)."""
    file = STATS_FILE
    malformed: set[str] = set()
    for key, entry in stats.items():
        spec = features.get(key.split("@")[0])
        if spec is None:
            continue
        for field, message in _entry_problems(key, entry, spec):
            malformed.add(key)
            yield _repairable(field, message, root, file) if "@" in key else Violation(field, message, file=file)
    keys = (*layout.VECTORS, *layout.MASK_KEYS.values())
    for key in keys:
        missing = [s for s in REQUIRED_STATS if s not in (stats.get(key) or {})]
        if missing:
            yield Violation(key, f"statistics {missing} missing (the normaliser needs them)", file=file)
    stored = {key for key in stats if "@" in key and key.split("@")[0] in keys}
    for key in sorted(stored - set(derived)):
        yield _repairable(key, f"statistics of {key.split('@', 1)[1]!r}, which has no frames in the data", root, file)
    for key in sorted(derived):
        name = key.split("@", 1)[1]
        if key not in stats:
            message = f"per-embodiment statistics missing for {name} (stock delete_episodes and split drop them)"
            yield _repairable(key, message, root, file)
        elif compare and key not in malformed:
            differing = _differing_stats(stats[key], derived[key])
            if differing:
                message = f"{differing} differ from those of the {name} frames in the data"
                yield _repairable(key, message, root, file)


# The EgoX contract, row by row -----------------------------------------------------------------------------------


def _check_vector(
    name: str,
    vector: layout.Vector,
    values: np.ndarray,
    mask: np.ndarray,
    structural: np.ndarray,
    episodes: np.ndarray,
    frames: np.ndarray,
    file: str,
) -> Iterator[Violation]:
    """Row-wise checks of one vector and its mask; ``structural`` is each row's embodiment mask."""
    mask_key = layout.MASK_KEYS[vector.key]
    checks = [
        (~np.isin(mask, (0.0, 1.0)), mask_key, "mask is not 0/1"),
        (~np.isfinite(values), name, "non-finite value"),
        ((mask == 0) & (values != 0) & np.isfinite(values), name, "masked value is not 0"),
        ((mask == 1) & (structural == 0), mask_key, "valid where the embodiment has no such dimension"),
    ]
    for bad, field, message in checks:
        for row, dim in zip(*np.nonzero(bad), strict=True):
            yield Violation(
                f"{field}[{vector.names[dim]}]",
                f"{message} ({values[row, dim] if field == name else mask[row, dim]})",
                int(episodes[row]),
                int(frames[row]),
                file,
            )
    for slot in vector.slots:
        if slot.kind != "pose":
            continue
        rot = vector.offsets[slot.name].start + 3
        checked = (mask[:, rot : rot + 6] == 1).all(axis=1) & np.isfinite(values[:, rot : rot + 6]).all(axis=1)
        error = np.zeros(len(values))
        error[checked] = geometry.rot6d_error(values[checked, rot : rot + 6].astype(np.float64))
        for row in np.flatnonzero(error > ROTATION_TOLERANCE):
            yield Violation(
                f"{name}.{slot.name}",
                f"6D rotation not orthonormal (error {error[row]:.3g})",
                int(episodes[row]),
                int(frames[row]),
                file,
            )


def _check_rows(data: list[_DataFile]) -> Iterator[Violation]:
    """Embodiment ids known and constant per episode; every vector and mask row against the contract."""
    known_ids = [spec.id for spec in EMBODIMENTS.values()]
    episode_embodiment: dict[int, int] = {}
    for data_file in data:
        table, file = data_file.table, data_file.file
        episodes = table.column("episode_index").to_numpy()
        frames = table.column("frame_index").to_numpy()
        ids = table.column(layout.EMBODIMENT_ID_KEY).to_numpy().reshape(-1)
        for row in np.flatnonzero(~np.isin(ids, known_ids)):
            yield Violation(
                layout.EMBODIMENT_ID_KEY,
                f"unknown embodiment id {ids[row]}",
                int(episodes[row]),
                int(frames[row]),
                file,
            )
        ids = np.where(np.isin(ids, known_ids), ids, -1)
        for episode, emb in zip(episodes, ids, strict=True):
            first = episode_embodiment.setdefault(int(episode), int(emb))
            if first != emb:
                yield Violation(
                    layout.EMBODIMENT_ID_KEY, f"changes within the episode ({first} -> {emb})", int(episode), None, file
                )
                episode_embodiment[int(episode)] = int(emb)
        for vector in layout.VECTORS.values():
            values = vector_column(table, vector.key, vector.size)
            mask = vector_column(table, layout.MASK_KEYS[vector.key], vector.size)
            structural = np.ones_like(mask)
            for emb_id in np.unique(ids[ids >= 0]):
                structural[ids == emb_id] = embodiment_by_id(emb_id).fillable_mask(vector.key)
            yield from _check_vector(vector.key, vector, values, mask, structural, episodes, frames, file)


# The stock loader ------------------------------------------------------------------------------------------------


def _check_lerobot_load(root: Path, episodes: _Episodes) -> Iterator[Violation]:
    """The stock ``LeRobotDataset`` loads ``root`` and reads its first and last frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        dataset = LeRobotDataset(f"local/{root.name}", root=root)
    except Exception as err:  # whatever the stock loader raises, a training run would raise too
        yield Violation("LeRobotDataset", f"the stock loader fails: {describe_error(err)}", file=str(root))
        return
    last = len(episodes) - 1
    ends = {(0, 0, 0), (len(dataset) - 1, last, int(episodes["length"][last]) - 1)}
    for index, episode, frame in sorted(ends):
        try:
            dataset[index]
        except Exception as err:  # as above: this frame is unreadable for training
            yield Violation(
                "LeRobotDataset", f"reading frame {index} fails: {describe_error(err)}", episode, frame, str(root)
            )


def validate_dataset(root: str | Path, *, load_with_lerobot: bool = True) -> list[Violation]:
    """Every violation found in the dataset at ``root``: empty when the stock ``LeRobotDataset`` loads it and it
    keeps the EgoX contract. ``load_with_lerobot=False`` skips the final stock load (the other checks still run)."""
    root = Path(root)
    if not (root / INFO_FILE).is_file():
        return [Violation(INFO_FILE, "missing: not a LeRobotDataset v3.0 root", file=str(root))]
    found: list[Violation] = []
    info = _read_json(root, INFO_FILE, found)
    if info is None:
        return found
    found.extend(_check_info_fields(info))
    if found:
        return found  # without these fields nothing else can be located
    found.extend(_check_info(info))
    egox_meta = _read_egox_meta(root, found)
    stats = _read_json(root, STATS_FILE, found)
    num_tasks = _read_tasks(root, info, found)
    episodes = _read_episodes(root, info, found)
    data = _read_data(root, found)
    if episodes is not None:
        if data:
            found.extend(_check_rows_against_episodes(data, episodes, info, num_tasks))
        found.extend(_check_videos(root, info, episodes))
    row_violations = list(_check_rows(data))
    found.extend(row_violations)
    tables = [data_file.table for data_file in data]
    if stats is not None:
        derived = embodiment_stats(tables)
        found.extend(_check_stats(stats, info["features"], derived, not row_violations and bool(data), root))
    if egox_meta is not None and data:
        found.extend(_check_egox_meta(egox_meta, info, embodiment_counts(tables), root))
    if load_with_lerobot and not found and episodes is not None:
        found.extend(_check_lerobot_load(root, episodes))
    return found
