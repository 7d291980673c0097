"""A local LeRobotDataset (v3.0; v2.1 through LeRobot's own conversion) of one robot -> EgoX episodes.

The source's ``observation.state`` / ``action`` are in joint space (or carry end-effector poses directly); a JSON
mapping file (:mod:`lerobot_egox.dataset_converters.robot_mapping`) says which columns are what and how to get
end-effector poses.

F_u is the gravity-aligned frame at ``fu_frame`` (world z up); EE poses are in the current F_u, keypoints in the
EE frame, the body pose is F_u relative to F_u at the episode's first frame. With ``action_source: "action"``
the EE targets are the forward kinematics of the commanded joints (in the current F_u); with ``"next_state"`` they
are the next EgoX frame's state, and the last frame's action is masked.
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_converters.kinematics import ForwardKinematics
from lerobot_egox.dataset_converters.lerobot_source import INFO_FILE, LeRobotSource
from lerobot_egox.dataset_converters.resampling import resample_indices
from lerobot_egox.dataset_converters.robot_mapping import BODY_JOINTS, ColumnEndEffector, FrameEndEffector, RobotMapping
from lerobot_egox.dataset_converters.run import SourceEpisode
from lerobot_egox.dataset_converters.source_checks import (
    check_fps,
    check_output_values,
    check_regular_file,
)
from lerobot_egox.dataset_converters.sources import ConverterSource, SourceRead, register_source
from lerobot_egox.embodiments import EmbodimentSpec
from lerobot_egox.errors import EgoXDataError

WORLD_UP = np.array([0.0, 0.0, 1.0])
CAMERA_FORWARD = np.array([0.0, 0.0, -1.0])  # MuJoCo cameras look along their -z axis
FRAME_FORWARD = np.array([1.0, 0.0, 0.0])  # sites and bodies: x forward


def _direct_pose(values: np.ndarray, fmt: str) -> np.ndarray:
    if fmt == "pose9":
        return geometry.transform_from_pose9(values)
    return geometry.se3(geometry.matrix_from_quat(values[3:7]), values[:3])


class _Kinematics:
    """The mapping's forward kinematics: F_u, EE poses and keypoints in the world for one joint configuration.
    A joint or frame the model lacks raises an EgoXDataError naming the mapping file and the field."""

    def __init__(self, mapping: RobotMapping) -> None:
        self.mapping = mapping
        self.fk = self._resolve("model", lambda: ForwardKinematics(mapping.model)) if mapping.model else None
        # (group, column position, model qpos addresses, ratios, offsets)
        self.slots: list[tuple[str, int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.fu_forward = mapping.fu_forward
        if self.fk is None:
            return
        fk = self.fk
        for name, group in mapping.groups.items():
            for position, joints in enumerate(group.model_joints):
                if joints:
                    names, ratios, offsets = zip(*joints, strict=True)
                    addresses = self._resolve(f"{name}.model_joints[{position}]", lambda n=names: fk.joint_addresses(n))
                    self.slots.append((name, position, addresses, np.array(ratios), np.array(offsets)))
        self.fu = self._resolve("fu_frame", lambda: fk.frame(mapping.fu_frame)) if mapping.fu_frame else None
        if self.fu_forward is None:
            self.fu_forward = CAMERA_FORWARD if self.fu is not None and self.fu[0] == "camera" else FRAME_FORWARD
        self.ee = {}
        for side, entry in mapping.ee.items():
            if isinstance(entry, FrameEndEffector):
                frame = self._resolve(f"ee.{side}.frame", lambda e=entry: fk.frame(e.frame))
                keypoints = [
                    self._resolve(f"ee.{side}.keypoints[{i}]", lambda k=k: fk.frame(k))
                    for i, k in enumerate(entry.keypoints or [])
                ]
                self.ee[side] = (frame, keypoints)

    def _resolve[T](self, field: str, lookup: Callable[[], T]) -> T:
        try:
            return lookup()
        except ValueError as err:
            raise EgoXDataError(str(err), file=self.mapping.file, field=field) from None

    def world(self, joints: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """``(world_from_fu, {side: (world_from_ee, world keypoints (K, 3))})`` for model-unit joint values."""
        if self.fk is None:
            return np.eye(4), {}
        for name, position, addresses, ratios, offsets in self.slots:
            self.fk.set_joints(addresses, offsets + ratios * joints[name][position])
        world_from_fu = np.eye(4)
        if self.fu is not None:
            world_from_fu = geometry.gravity_aligned_frame(self.fk.pose(self.fu), self.fu_forward, WORLD_UP)
        ee = {
            side: (self.fk.pose(frame), np.array([self.fk.pose(k)[:3, 3] for k in keypoints]).reshape(-1, 3))
            for side, (frame, keypoints) in self.ee.items()
        }
        return world_from_fu, ee


@dataclass
class _FrameKinematics:
    """One source frame in the world: measured joints, F_u, EE poses and keypoints; commanded F_u and EE."""

    joints: dict[str, np.ndarray]
    world_from_fu: np.ndarray
    ee: dict[str, tuple[np.ndarray, np.ndarray | None]]
    target_world_from_fu: np.ndarray
    target_ee: dict[str, tuple[np.ndarray, np.ndarray | None]]


def _frame_kinematics(
    mapping: RobotMapping, kin: _Kinematics, state: np.ndarray, action: np.ndarray
) -> _FrameKinematics:
    measured, commanded = {}, {}
    for name, group in mapping.groups.items():
        measured[name], commanded[name] = group.values(state, action)
    target_world_from_fu, target_ee = kin.world(commanded)
    world_from_fu, ee = kin.world(measured)
    for side, entry in mapping.ee.items():
        if isinstance(entry, ColumnEndEffector):  # direct EE poses, given in F_u
            pose = world_from_fu @ _direct_pose(state[entry.state], entry.format)
            if entry.action is not None:
                target = world_from_fu @ _direct_pose(action[entry.action], entry.format)
            ee[side], target_ee[side] = (pose, None), (pose if entry.action is None else target, None)
    return _FrameKinematics(measured, world_from_fu, ee, target_world_from_fu, target_ee)


def _slots(spec: EmbodimentSpec, fu_from_world: np.ndarray, ee: dict) -> dict:
    """EE pose and keypoint slot values of one side set, with poses moved from the world into F_u."""
    out = {}
    for side, (world_from_ee, keypoints) in ee.items():
        out[f"{side}_ee_pose"] = fu_from_world @ world_from_ee
        if spec.num_keypoints:
            out[f"{side}_ee_keypoints"] = (
                None
                if keypoints is None or len(keypoints) == 0
                else geometry.transform_points(geometry.se3_inverse(world_from_ee), keypoints)
            )
    return out


def robot_frames(
    source: LeRobotSource, episode: int, mapping: RobotMapping, kin: _Kinematics, image_size: tuple[int, int]
) -> Iterator[dict]:
    """Yield the ``EgoXDatasetWriter.add_frame`` arguments of one source episode, resampled to ``layout.FPS``."""
    where = {"file": str(source.label), "episode": episode}
    keys = [mapping.state_key, mapping.action_key]
    if source.meta.features[mapping.camera]["dtype"] == "image":
        keys.append(mapping.camera)
    rows = source.columns(episode, keys)
    if source.meta.features[mapping.camera]["dtype"] == "video":
        source.check_video_duration(episode, mapping.camera)
    state = np.stack(rows[mapping.state_key]).astype(np.float64)
    action = np.stack(rows[mapping.action_key]).astype(np.float64)
    for name, values in ((mapping.state_key, state), (mapping.action_key, action)):
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            raise EgoXDataError("non-finite value", frame=int(np.flatnonzero(bad)[0]), field=name, **where)
    task_indices = rows["task_index"].astype(np.int64)
    if mapping.task is None and not set(task_indices.tolist()) <= set(source.tasks):
        missing = sorted(set(task_indices.tolist()) - set(source.tasks))
        raise EgoXDataError(f"task indices {missing} are not in meta/tasks", field="task_index", **where)
    idx = resample_indices(len(state), source.meta.fps)
    spec = mapping.spec
    frames = []
    for i in idx:
        try:
            frames.append(_frame_kinematics(mapping, kin, state[i], action[i]))
        except ValueError as err:  # F_u undefined: the frame's viewing axis points along gravity
            raise EgoXDataError(
                f"{err}; check fu_frame and fu_forward in {mapping.file}", frame=int(i), field="fu_frame", **where
            ) from None
    fu_from_world = [geometry.se3_inverse(f.world_from_fu) for f in frames]
    start = fu_from_world[0]
    action_slots = spec.slot_sizes(layout.ACTION_KEY)
    state_valid = {
        name: group.present for name, group in mapping.groups.items() if name != BODY_JOINTS and not group.present.all()
    }
    last = len(idx) - 1
    for k, image in enumerate(source.frames(episode, mapping.camera, idx, image_size, rows)):
        now = frames[k]
        joints = {name: values for name, values in now.joints.items() if name != BODY_JOINTS}
        state_slots = {"body_pose": start @ now.world_from_fu, **_slots(spec, fu_from_world[k], now.ee), **joints}
        if mapping.action_source == "action":
            targets = {"body_pose": start @ now.target_world_from_fu, **_slots(spec, fu_from_world[k], now.target_ee)}
        elif k < last:
            nxt = frames[k + 1]
            targets = {"body_pose": start @ nxt.world_from_fu, **_slots(spec, fu_from_world[k], nxt.ee)}
        else:
            targets = {}
        action_values = {name: targets.get(name) for name in action_slots}
        for values in (state_slots, action_values):
            check_output_values(values, str(source.label), int(idx[k]), episode=episode)
        yield {
            "embodiment": spec.name,
            "image": image,
            "task": mapping.task or source.tasks[int(task_indices[idx[k]])],
            "state": state_slots,
            "action": action_values,
            "state_valid": state_valid,
        }


def v30_copy_path(work: Path) -> Path:
    """Where a v2.x source is converted to v3.0 for the conversion whose output root is ``work``."""
    return work.parent / f".{work.name}.source-v30"


def remove_v30_copies(work: Path) -> None:
    """Remove the v3.0 copy of :func:`v30_copy_path` and the siblings LeRobot's converter makes next to it."""
    copy = v30_copy_path(work)
    for path in (copy, copy.parent / f"{copy.name}_old", copy.parent / f"{copy.name}_v30"):
        shutil.rmtree(path, ignore_errors=True)


def _episode_of(path: Path) -> int:
    """The episode index in a v2.1 file name ``episode_000123.<ext>``."""
    prefix, _, number = path.stem.rpartition("_")
    if prefix != "episode" or not number.isdigit():
        raise EgoXDataError("a v2.1 file is named episode_<index>; rename or remove it", file=str(path))
    return int(number)


def _jsonl_episodes(path: Path) -> set[int]:
    if not path.is_file():
        raise EgoXDataError(
            "missing; LeRobot's v2.1 -> v3.0 converter needs it (a v2.0 dataset is first converted to v2.1 by "
            "LeRobot's convert_dataset_v20_to_v21)",
            file=str(path),
        )
    out = set()
    for line_number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            out.add(int(json.loads(line)["episode_index"]))
        except (ValueError, KeyError, TypeError):
            raise EgoXDataError(
                f"line {line_number} has no integer episode_index", file=str(path), field="episode_index"
            ) from None
    return out


def check_v21_layout(src: Path, info: dict) -> None:
    """A v2.1 dataset's episodes must agree between ``meta/info.json``, ``meta/episodes.jsonl``,
    ``meta/episodes_stats.jsonl``, the data files and every camera's videos (LeRobot's converter otherwise fails
    with ``Number of episodes is not the same``, naming nothing); cheap, so it runs before the copy."""
    listed = _jsonl_episodes(src / "meta" / "episodes.jsonl")
    total = info.get("total_episodes")
    if total != len(listed):
        raise EgoXDataError(
            f"says {total} episodes but meta/episodes.jsonl lists {len(listed)}; correct total_episodes",
            file=str(src / INFO_FILE),
            field="total_episodes",
        )
    found = {
        "meta/episodes_stats.jsonl": (
            src / "meta" / "episodes_stats.jsonl",
            _jsonl_episodes(src / "meta" / "episodes_stats.jsonl"),
        )
    }
    found["data"] = (src / "data", {_episode_of(p) for p in src.glob("data/*/*.parquet")})
    for key, feature in info.get("features", {}).items():
        if feature.get("dtype") == "video":
            found[key] = (src / "videos", {_episode_of(p) for p in src.glob(f"videos/*/{key}/*.mp4")})
    for name, (path, episodes) in found.items():
        if episodes != listed:
            missing, extra = sorted(listed - episodes), sorted(episodes - listed)
            raise EgoXDataError(
                f"has {len(episodes)} episodes but meta/episodes.jsonl lists {len(listed)} (missing {missing[:10]}, "
                f"not listed {extra[:10]}); restore the files or remove those episodes from meta/*.jsonl",
                file=str(path),
                field=name,
            )


def _v30_root(src: Path, info: dict, work: Path) -> Path:
    """``src`` when it is a v3.0 dataset; for v2.x, a converted copy made with LeRobot's own converter (removed
    again if the conversion fails)."""
    if not str(info.get("codebase_version", "")).startswith("v2"):
        return src
    from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset

    check_v21_layout(src, info)
    copy = v30_copy_path(work)
    remove_v30_copies(work)
    try:
        shutil.copytree(src, copy)
        convert_dataset(repo_id=f"local/{src.name}", root=copy, push_to_hub=False)
    except Exception as err:
        remove_v30_copies(work)
        raise EgoXDataError(f"LeRobot's v2.1 -> v3.0 conversion failed: {err}", file=str(src)) from err
    except BaseException:
        remove_v30_copies(work)
        raise
    shutil.rmtree(copy.parent / f"{copy.name}_old", ignore_errors=True)
    return copy


def _read_info(src: Path) -> dict:
    """``meta/info.json`` of a LeRobotDataset root, checked for what is needed before any expensive work."""
    path = src / INFO_FILE
    if not path.exists():
        raise FileNotFoundError(f"{src} is not a LeRobotDataset root (meta/info.json missing)")
    for file in src.rglob("*"):  # a FIFO or device among the files would block a reader forever
        if not file.is_dir() and not file.is_file():
            check_regular_file(file)
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EgoXDataError(f"unreadable (not UTF-8 JSON): {err}", file=str(path)) from None
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise EgoXDataError("no features object", file=str(path), field="features")
    for key, feature in info["features"].items():
        if not isinstance(feature, dict) or not isinstance(feature.get("shape"), list) or not feature["shape"]:
            raise EgoXDataError("a feature needs dtype and shape", file=str(path), field=f"features.{key}")
    check_fps(info.get("fps"), str(path))
    return info


def source_episodes(
    src: str | Path,
    embodiment: str,
    mapping_path: str | Path,
    image_size: tuple[int, int],
    src_repo_id: str | None = None,
    work: str | Path | None = None,
) -> tuple[list[SourceEpisode], dict]:
    """The episodes of a local LeRobotDataset as conversion inputs, and the settings to record.

    The cheap checks (the source's ``meta/info.json``, the mapping against its features, the model's joints and
    frames) run first. A v2.x dataset is then converted by LeRobot's v2.1 -> v3.0 converter into
    :func:`v30_copy_path` of ``work`` (the output root; :func:`remove_v30_copies` when done); the source itself is
    never modified.
    """
    src = Path(src)
    info = _read_info(src)
    mapping = RobotMapping.load(mapping_path, embodiment, info["features"])
    kin = _Kinematics(mapping)
    root = _v30_root(src, info, Path(work) if work else src)
    source = LeRobotSource(root, src_repo_id, label=src)
    settings = {"embodiment": embodiment, "mapping": mapping.raw}
    episodes = [
        SourceEpisode(name=f"episode_{ep:06d}", frames=partial(robot_frames, source, ep, mapping, kin, image_size))
        for ep in range(source.meta.total_episodes)
    ]
    return episodes, settings


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--embodiment", required=True, help="EgoX embodiment name of the robot")
    parser.add_argument("--mapping", type=Path, required=True, help="JSON mapping of columns, model and sites")
    parser.add_argument("--src_repo_id", default=None, help="repo id of the source dataset (default local/<src name>)")


def _read(args: argparse.Namespace, image_size: tuple[int, int]) -> SourceRead:
    episodes, settings = source_episodes(
        args.src, args.embodiment, args.mapping, image_size, src_repo_id=args.src_repo_id, work=args.root
    )
    return SourceRead(episodes, settings)


def _remove_v30_copy(args: argparse.Namespace) -> None:
    remove_v30_copies(args.root.absolute())


register_source(
    ConverterSource(
        name="lerobot",
        help="a local LeRobotDataset (v3.0 or v2.1)",
        add_arguments=_add_arguments,
        read=_read,
        cleanup=_remove_v30_copy,
    )
)
