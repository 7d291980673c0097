"""A local LeRobotDataset (v3.0; v2.1 through LeRobot's own conversion) of one robot -> EgoX episodes.

The source's ``observation.state`` / ``action`` are in joint space (or carry end-effector poses directly). A JSON
mapping file says which columns are what and how to get end-effector poses (all keys but ``camera`` optional)::

    {
      "camera": "observation.images.front",        # the main camera feature (video or image)
      "model": "arm.xml",                           # MJCF or URDF relative to the mapping file, or egox:<name>
      "fu_frame": "camera:head",                    # the frame F_u is attached to ("camera:", "site:", "body:")
      "fu_forward": [1, 0, 0],                      # its viewing axis (default [0, 0, -1] for cameras, else x)
      "robot_joints": {"columns": ["j1", "j2"], "model_joints": ["j1", "j2"]},
      "ee_joints": {"columns": ["grip"], "model_joints": [["finger_a", "finger_b"]], "scale": [0.05]},
      "body_joints": {"columns": ["base_x", "base_y", "base_yaw"], "model_joints": ["x", "y", "yaw"]},
      "ee": {"right": {"frame": "site:ee", "keypoints": ["site:tip_a", "site:tip_b"]}},
      "action_source": "action",                    # or "next_state"
      "state_key": "observation.state", "action_key": "action", "task": null
    }

``columns`` are names from the feature's ``names`` or integer indices, in the order of the embodiment's registry
joint names; ``action_columns`` (default: the same names or indices in ``action``; ``null``: not commanded, the
state value is used) picks the commanded values. Values are stored and fed to the model as ``value * scale +
offset`` (defaults 1 and 0); a column can drive several model joints (mimic fingers) or none (``[]``); a
mimic joint with its own law is ``{"joint": name, "ratio": r, "offset": o}`` (model value ``o + r * value``).
``body_joints`` (any number of columns, same form) drive model joints that are not EgoX joints, such as a mobile
base's or a trunk's odometry modelled as joints: they only move the forward kinematics (F_u, so the body pose,
and the EE poses), and are not stored.
An ``ee`` side given as ``{"state_columns": [...], "action_columns": [...], "format": "pose9" | "xyz_quat"}``
(quaternion w, x, y, z) is taken directly, already in F_u.

F_u is the gravity-aligned frame at ``fu_frame`` (world z up); EE poses are in the current F_u, keypoints in the
EE frame, the body pose is F_u relative to F_u at the episode's first frame. With ``action_source: "action"``
the EE targets are the forward kinematics of the commanded joints (in the current F_u); with ``"next_state"`` they
are the next EgoX frame's state, and the last frame's action is masked.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_converters.kinematics import EGOX_MODEL_PREFIX, ForwardKinematics
from lerobot_egox.dataset_converters.lerobot_source import LeRobotSource
from lerobot_egox.dataset_converters.resampling import resample_indices
from lerobot_egox.dataset_converters.run import SourceEpisode
from lerobot_egox.embodiments import EmbodimentSpec, get_embodiment
from lerobot_egox.errors import EgoXDataError

WORLD_UP = np.array([0.0, 0.0, 1.0])
BODY_JOINTS = "body_joints"  # the mapping group of model joints that only move the kinematics
POSE_FORMATS = {"pose9": 9, "xyz_quat": 7}
_MAPPING_KEYS = {
    "camera",
    "model",
    "fu_frame",
    "fu_forward",
    "robot_joints",
    "ee_joints",
    "body_joints",
    "ee",
    "action_source",
    "state_key",
    "action_key",
    "task",
}


def _flat_names(feature: dict | None) -> list[str]:
    names = (feature or {}).get("names") or []
    if isinstance(names, dict):  # older datasets: {"motors": [...]}
        names = next(iter(names.values()), [])
    return [str(n) for n in names]


def _resolve(columns: list, names: list[str], size: int, where: str, file: str) -> np.ndarray:
    out = []
    for column in columns:
        if isinstance(column, str):
            if column not in names:
                raise EgoXDataError(f"no column named {column!r}; names are {names}", file=file, field=where)
            out.append(names.index(column))
        elif isinstance(column, int) and 0 <= column < size:
            out.append(column)
        else:
            raise EgoXDataError(f"column {column!r} is not a name or an index below {size}", file=file, field=where)
    return np.asarray(out, dtype=np.int64)


@dataclass
class JointGroup:
    """Source columns of one joint slot, the model joints they drive and the unit conversion."""

    state_columns: np.ndarray
    action_columns: np.ndarray | None
    model_joints: list[list[tuple[str, float, float]]]  # per column: (model joint, ratio, offset)
    scale: np.ndarray
    offset: np.ndarray

    def values(self, state: np.ndarray, action: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(state values, commanded values)`` in model units for one frame."""
        current = state[self.state_columns] * self.scale + self.offset
        if action is None or self.action_columns is None:
            return current, current
        return current, action[self.action_columns] * self.scale + self.offset


@dataclass
class RobotMapping:
    """A parsed, checked mapping file (see the module docstring)."""

    file: str
    spec: EmbodimentSpec
    camera: str
    state_key: str
    action_key: str
    action_source: str
    task: str | None
    model: str | Path | None
    fu_frame: str | None
    fu_forward: np.ndarray
    groups: dict[str, JointGroup] = field(default_factory=dict)
    ee: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path, embodiment: str, features: dict) -> RobotMapping:
        path = Path(path)
        file = str(path)
        try:
            raw = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise EgoXDataError(f"unreadable mapping: {err}", file=file) from None
        unknown = sorted(set(raw) - _MAPPING_KEYS)
        if unknown:
            raise EgoXDataError(f"unknown keys {unknown}; known: {sorted(_MAPPING_KEYS)}", file=file)
        spec = get_embodiment(embodiment)
        state_key, action_key = raw.get("state_key", "observation.state"), raw.get("action_key", "action")
        for key, name in ((state_key, "state_key"), (action_key, "action_key"), (raw.get("camera"), "camera")):
            if key not in features:
                raise EgoXDataError(f"{key!r} is not a feature of the source dataset", file=file, field=name)
        if features[raw["camera"]]["dtype"] not in ("video", "image"):
            raise EgoXDataError("the camera feature is not a video or image", file=file, field="camera")
        action_source = raw.get("action_source", "action")
        if action_source not in ("action", "next_state"):
            raise EgoXDataError("must be 'action' or 'next_state'", file=file, field="action_source")
        state_names, action_names = _flat_names(features[state_key]), _flat_names(features[action_key])
        state_size, action_size = features[state_key]["shape"][0], features[action_key]["shape"][0]
        model = raw.get("model")
        fu_frame = raw.get("fu_frame")
        default_forward = [0.0, 0.0, -1.0] if fu_frame and fu_frame.startswith("camera:") else [1.0, 0.0, 0.0]
        mapping = cls(
            file=file,
            spec=spec,
            camera=raw["camera"],
            state_key=state_key,
            action_key=action_key,
            action_source=action_source,
            task=raw.get("task"),
            model=_model_source(model, path.parent),
            fu_frame=fu_frame,
            fu_forward=np.asarray(raw.get("fu_forward", default_forward), dtype=np.float64),
        )
        groups = (("robot_joints", spec.joint_names), ("ee_joints", spec.ee_joint_names), (BODY_JOINTS, None))
        for slot, expected in groups:
            group = raw.get(slot)
            if group is None:
                if expected:
                    raise EgoXDataError(f"{spec.name} has {slot} {list(expected)}: map them", file=file, field=slot)
                continue
            columns = group.get("columns", [])
            if expected is None and (not columns or len(group.get("model_joints", [])) != len(columns)):
                raise EgoXDataError("columns and one model joint per column", file=file, field=slot)
            if expected is not None and len(columns) != len(expected):
                raise EgoXDataError(
                    f"{len(columns)} columns, but {spec.name} has {len(expected)}: {list(expected)}",
                    file=file,
                    field=f"{slot}.columns",
                )
            action_cols = group.get("action_columns", columns)
            model_joints = [_model_joints(j, file, f"{slot}.model_joints") for j in group.get("model_joints", [])]
            if model_joints and len(model_joints) != len(columns):
                raise EgoXDataError("one entry per column", file=file, field=f"{slot}.model_joints")
            mapping.groups[slot] = JointGroup(
                state_columns=_resolve(columns, state_names, state_size, f"{slot}.columns", file),
                action_columns=None
                if action_cols is None
                else _resolve(action_cols, action_names, action_size, f"{slot}.action_columns", file),
                model_joints=model_joints or [[] for _ in columns],
                scale=np.asarray(group.get("scale", np.ones(len(columns))), dtype=np.float64),
                offset=np.asarray(group.get("offset", np.zeros(len(columns))), dtype=np.float64),
            )
        for side in spec.sides:
            entry = raw.get("ee", {}).get(side)
            if entry is None:
                raise EgoXDataError(f"{spec.name} has a {side} end effector: map it", file=file, field=f"ee.{side}")
            if "frame" in entry:
                if mapping.model is None:
                    raise EgoXDataError("an EE frame needs a 'model'", file=file, field=f"ee.{side}.frame")
                keypoints = entry.get("keypoints")
                if keypoints is not None and len(keypoints) != spec.num_keypoints:
                    raise EgoXDataError(
                        f"{len(keypoints)} keypoints, but {spec.name} has {list(spec.keypoint_names)}",
                        file=file,
                        field=f"ee.{side}.keypoints",
                    )
                mapping.ee[side] = {"frame": entry["frame"], "keypoints": keypoints}
            else:
                fmt = entry.get("format", "pose9")
                if fmt not in POSE_FORMATS:
                    raise EgoXDataError(f"format must be one of {sorted(POSE_FORMATS)}", file=file, field=f"ee.{side}")
                cols = entry.get("state_columns", [])
                if len(cols) != POSE_FORMATS[fmt]:
                    raise EgoXDataError(
                        f"{len(cols)} columns for format {fmt}", file=file, field=f"ee.{side}.state_columns"
                    )
                acols = entry.get("action_columns")
                mapping.ee[side] = {
                    "format": fmt,
                    "state": _resolve(cols, state_names, state_size, f"ee.{side}.state_columns", file),
                    "action": None
                    if acols is None
                    else _resolve(acols, action_names, action_size, f"ee.{side}.action_columns", file),
                }
        if mapping.fu_frame is not None and mapping.model is None:
            raise EgoXDataError("fu_frame needs a 'model'", file=file, field="fu_frame")
        return mapping


def _model_joints(entry: str | list, file: str, where: str) -> list[tuple[str, float, float]]:
    """One column's model joints as (name, ratio, offset): a name, or a list of names and mimic laws."""
    out = []
    for joint in [entry] if isinstance(entry, str) else entry:
        if isinstance(joint, str):
            out.append((joint, 1.0, 0.0))
        elif isinstance(joint, dict) and isinstance(joint.get("joint"), str):
            out.append((joint["joint"], float(joint.get("ratio", 1.0)), float(joint.get("offset", 0.0))))
        else:
            raise EgoXDataError(
                f"{joint!r} is not a joint name or a {{joint, ratio, offset}} law", file=file, field=where
            )
    return out


def _model_source(model: str | None, base: Path) -> str | Path | None:
    """A mapping's ``model``: a file relative to the mapping's directory, or ``egox:<embodiment>`` as is."""
    if not model:
        return None
    return model if model.startswith(EGOX_MODEL_PREFIX) else base / model


def _direct_pose(values: np.ndarray, fmt: str) -> np.ndarray:
    if fmt == "pose9":
        return geometry.transform_from_pose9(values)
    return geometry.se3(geometry.matrix_from_quat(values[3:7]), values[:3])


class _Kinematics:
    """The mapping's forward kinematics: F_u, EE poses and keypoints in the world for one joint configuration."""

    def __init__(self, mapping: RobotMapping) -> None:
        self.mapping = mapping
        self.fk = ForwardKinematics(mapping.model) if mapping.model else None
        # (group, column position, model qpos addresses, ratios, offsets)
        self.slots: list[tuple[str, int, np.ndarray, np.ndarray, np.ndarray]] = []
        if self.fk is None:
            return
        for name, group in mapping.groups.items():
            for position, joints in enumerate(group.model_joints):
                if joints:
                    names, ratios, offsets = zip(*joints, strict=True)
                    self.slots.append(
                        (name, position, self.fk.joint_addresses(list(names)), np.array(ratios), np.array(offsets))
                    )
        self.fu = self.fk.frame(mapping.fu_frame) if mapping.fu_frame else None
        self.ee = {
            side: (self.fk.frame(e["frame"]), [self.fk.frame(k) for k in e["keypoints"] or []])
            for side, e in mapping.ee.items()
            if "frame" in e
        }

    def world(self, joints: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """``(world_from_fu, {side: (world_from_ee, world keypoints (K, 3))})`` for model-unit joint values."""
        if self.fk is None:
            return np.eye(4), {}
        for name, position, addresses, ratios, offsets in self.slots:
            self.fk.set_joints(addresses, offsets + ratios * joints[name][position])
        world_from_fu = np.eye(4)
        if self.fu is not None:
            world_from_fu = geometry.gravity_aligned_frame(self.fk.pose(self.fu), self.mapping.fu_forward, WORLD_UP)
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
        if "format" in entry:  # direct EE poses, given in F_u
            pose = world_from_fu @ _direct_pose(state[entry["state"]], entry["format"])
            if entry["action"] is not None:
                target = world_from_fu @ _direct_pose(action[entry["action"]], entry["format"])
            ee[side], target_ee[side] = (pose, None), (pose if entry["action"] is None else target, None)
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
    file = f"{source.root} episode {episode}"
    keys = [mapping.state_key, mapping.action_key]
    if source.meta.features[mapping.camera]["dtype"] == "image":
        keys.append(mapping.camera)
    rows = source.columns(episode, keys)
    state = np.stack(rows[mapping.state_key]).astype(np.float64)
    action = np.stack(rows[mapping.action_key]).astype(np.float64)
    for name, values in ((mapping.state_key, state), (mapping.action_key, action)):
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            raise EgoXDataError("non-finite value", file=file, frame=int(np.flatnonzero(bad)[0]), field=name)
    idx = resample_indices(len(state), source.meta.fps)
    spec = mapping.spec
    frames = [_frame_kinematics(mapping, kin, state[i], action[i]) for i in idx]
    fu_from_world = [geometry.se3_inverse(f.world_from_fu) for f in frames]
    start = fu_from_world[0]
    action_slots = spec.slot_sizes(layout.ACTION_KEY)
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
        yield {
            "embodiment": spec.name,
            "image": image,
            "task": mapping.task or source.tasks[int(rows["task_index"][idx[k]])],
            "state": state_slots,
            "action": {name: targets.get(name) for name in action_slots},
        }


def v30_copy_path(work: Path) -> Path:
    """Where a v2.x source is converted to v3.0 for the conversion whose output root is ``work``."""
    return work.parent / f".{work.name}.source-v30"


def _v30_root(src: Path, work: Path) -> Path:
    """``src`` when it is a v3.0 dataset; for v2.x, a converted copy made with LeRobot's own converter."""
    info = json.loads((src / "meta" / "info.json").read_text())
    if not str(info.get("codebase_version", "")).startswith("v2"):
        return src
    from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset

    copy = v30_copy_path(work)
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(src, copy)
    convert_dataset(repo_id=f"local/{src.name}", root=copy, push_to_hub=False)
    shutil.rmtree(copy.parent / f"{copy.name}_old", ignore_errors=True)
    return copy


def source_episodes(
    src: str | Path,
    embodiment: str,
    mapping_path: str | Path,
    image_size: tuple[int, int],
    src_repo_id: str | None = None,
    work: str | Path | None = None,
) -> tuple[list[SourceEpisode], dict]:
    """The episodes of a local LeRobotDataset as conversion inputs, and the settings to record.

    A v2.x dataset is first converted by LeRobot's v2.1 -> v3.0 converter into :func:`v30_copy_path` of ``work``
    (the output root; remove it when done); the source itself is never modified.
    """
    src = Path(src)
    if not (src / "meta" / "info.json").exists():
        raise FileNotFoundError(f"{src} is not a LeRobotDataset root (meta/info.json missing)")
    root = _v30_root(src, Path(work) if work else src)
    source = LeRobotSource(root, src_repo_id)
    mapping = RobotMapping.load(mapping_path, embodiment, source.meta.features)
    kin = _Kinematics(mapping)
    settings = {"embodiment": embodiment, "mapping": json.loads(Path(mapping_path).read_text())}
    episodes = [
        SourceEpisode(name=f"episode_{ep:06d}", frames=partial(robot_frames, source, ep, mapping, kin, image_size))
        for ep in range(source.meta.total_episodes)
    ]
    return episodes, settings
