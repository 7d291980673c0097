"""The mapping file of ``egox-convert lerobot``: which source columns are what, and how to get end-effector poses.

A JSON object (all keys but ``camera`` optional)::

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

``columns`` are names from the feature's ``names`` (a list, a nested list or ``{"motors": [...]}``) or integer
indices, in the order of the embodiment's registry joint names, or ``null`` for a joint the source lacks (stored
masked, its model joints held at its ``offset``); ``action_columns`` (default: the same names or indices in
``action``; ``null``: not commanded, the state value is used) picks the commanded values. Values are stored and
fed to the model as ``value * scale + offset`` (defaults 1 and 0); a column can drive several model joints (mimic
fingers) or none (``[]``); a mimic joint with its own law is ``{"joint": name, "ratio": r, "offset": o}`` (model
value ``o + r * value``). ``body_joints`` (any number of columns, same form) drive model joints that are not EgoX
joints, such as a mobile base's or a trunk's odometry modelled as joints: they only move the forward kinematics
(F_u, so the body pose, and the EE poses), and are not stored. An ``ee`` side is either a model ``frame`` (with
optional ``keypoints``), reached through forward kinematics, or ``{"state_columns": [...], "action_columns": [...],
"format": "pose9" | "xyz_quat"}`` (quaternion w, x, y, z), a pose taken directly, already in F_u.

The file is read into the dataclasses below by draccus (LeRobot's configuration library), which refuses unknown
keys and values of the wrong kind; :meth:`RobotMapping.load` then checks it against the source dataset's features
and the embodiment. Every problem raises an :class:`~lerobot_egox.errors.EgoXDataError` naming the mapping file and
the field (``robot_joints.model_joints[2].ratio``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import draccus
import numpy as np
from draccus.parsers.decoding import decode_dataclass
from draccus.utils import DecodingError

from lerobot_egox.dataset_converters.kinematics import EGOX_MODEL_PREFIX
from lerobot_egox.dataset_converters.source_checks import check_number, check_regular_file
from lerobot_egox.embodiments import EmbodimentSpec, get_embodiment
from lerobot_egox.errors import EgoXDataError

BODY_JOINTS = "body_joints"  # the mapping group of model joints that only move the kinematics
POSE_FORMATS = {"pose9": 9, "xyz_quat": 7}  # direct EE pose formats and their column counts
ABSENT = -1  # the column index of a joint the source lacks (``null`` in ``columns``)

# ---- the file's schema, decoded by draccus ------------------------------------------------------------------------


class Name(str):
    """A JSON string naming a feature, a column, a joint or a frame (draccus alone would turn ``5`` into ``"5"``)."""


class Number(float):
    """A JSON number (not a bool, not a string) that is finite and fits float32."""


class ColumnList(list):
    """Source columns: names from the feature's ``names``, integer indices or ``null``; checked against the source's
    features by :func:`resolve_columns`."""


class JointLaws(list):
    """The model joints one column drives: a joint name, a :class:`MimicLaw`, or a list of them (``[]``: none)."""


class Section:
    """A JSON object of the mapping file whose keys are the fields of the dataclass."""


@dataclass
class MimicLaw(Section):
    """A model joint driven by a column: model value = ``offset + ratio * column value``."""

    joint: Name
    ratio: Number = 1.0
    offset: Number = 0.0


class _SameAsColumns(ColumnList):
    """``action_columns`` left out: the state's column names or indices, looked up in the action."""


SAME_AS_COLUMNS = _SameAsColumns()


@dataclass
class JointColumns(Section):
    """One joint slot (or the body joints): its source columns, the model joints they drive and the unit change."""

    columns: ColumnList = field(default_factory=ColumnList)
    model_joints: list[JointLaws] = field(default_factory=list)
    action_columns: ColumnList | None = field(default_factory=lambda: SAME_AS_COLUMNS)  # None: not commanded
    scale: Any = 1.0  # one number for every column or one per column, checked by :func:`per_column`
    offset: Any = 0.0


@dataclass
class EndEffectorSource(Section):
    """Where one side's EE pose comes from: a model ``frame`` (and ``keypoints``) through forward kinematics, or
    ``state_columns`` / ``action_columns`` holding the pose in F_u in ``format``."""

    frame: Name | None = None
    keypoints: list[Name] | None = None
    state_columns: ColumnList = field(default_factory=ColumnList)
    action_columns: ColumnList | None = None
    format: Literal["pose9", "xyz_quat"] = "pose9"


@dataclass
class EndEffectors(Section):
    """The end effectors by side."""

    left: EndEffectorSource | None = None
    right: EndEffectorSource | None = None


@dataclass
class MappingFile(Section):
    """A whole mapping file, as written (see the module docstring)."""

    camera: Name | None = None  # required; checked against the source's cameras, which the error lists
    model: Name | None = None
    fu_frame: Name | None = None
    fu_forward: list[Number] | None = None
    robot_joints: JointColumns | None = None
    ee_joints: JointColumns | None = None
    body_joints: JointColumns | None = None
    ee: EndEffectors = field(default_factory=EndEffectors)
    action_source: Literal["action", "next_state"] = "action"
    state_key: Name = "observation.state"
    action_key: Name = "action"
    task: Name | None = None


@draccus.decode.register(Name, include_subclasses=True)
def _decode_name(cls: type, raw: Any, path: tuple[str, ...]) -> str:
    if not isinstance(raw, str):
        raise DecodingError(path, f"must be a string, got {json.dumps(raw)}")
    return raw


@draccus.decode.register(Number, include_subclasses=True)
def _decode_number(cls: type, raw: Any, path: tuple[str, ...]) -> float:
    try:
        return check_number(raw, "", "")
    except EgoXDataError as err:
        raise DecodingError(path, err.reason) from None


@draccus.decode.register(ColumnList, include_subclasses=True)
def _decode_columns(cls: type, raw: Any, path: tuple[str, ...]) -> list:
    if not isinstance(raw, list):
        raise DecodingError(path, f"columns must be lists (of column names, indices or null), got {json.dumps(raw)}")
    return raw


@draccus.decode.register(JointLaws, include_subclasses=True)
def _decode_joint_laws(cls: type, raw: Any, path: tuple[str, ...]) -> list[MimicLaw]:
    laws = []
    for joint in raw if isinstance(raw, list) else [raw]:
        if isinstance(joint, str):
            laws.append(MimicLaw(Name(joint)))
        elif isinstance(joint, dict):
            laws.append(_decode_section(MimicLaw, joint, path))
        else:
            raise DecodingError(path, f"{json.dumps(joint)} is not a joint name or a {{joint, ratio, offset}} law")
    return laws


@draccus.decode.register(Section, include_subclasses=True)
def _decode_section(cls: type, raw: Any, path: tuple[str, ...]) -> Any:
    known = sorted(f.name for f in dataclasses.fields(cls))
    if not isinstance(raw, dict):
        raise DecodingError(path, f"must be a JSON object {{...}} with the keys {known}, got {json.dumps(raw)}")
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise DecodingError(path, f"unknown keys {unknown}; known: {known}")
    return decode_dataclass(cls, raw, path)


def _field_name(path: tuple[str, ...]) -> str | None:
    """``("ee", "right", "keypoints", "0")`` -> ``"ee.right.keypoints[0]"``."""
    name = ""
    for part in path:
        name += f"[{part}]" if part.isdigit() else f".{part}" if name else part
    return name or None


_ALTERNATIVES = "Could not decode the value into any of the given types:"


def _located(error: DecodingError, file: str) -> EgoXDataError:
    """The innermost decoding error (an optional value wraps the error of its value) naming the file and field."""
    while isinstance(error.__cause__, DecodingError):
        error = error.__cause__
    message = error.message
    if "Underlying error is" in message:  # draccus wrapping a value it could not decode at all
        message = message.split("Underlying error is", 1)[1].strip().strip('"')
    if message.startswith(_ALTERNATIVES):  # an optional value: "<type>: <why>" for each type tried
        reasons = message[len(_ALTERNATIVES) :].splitlines()
        message = "; ".join(line.split(": ", 1)[-1].strip() for line in reasons if line.strip())
    return EgoXDataError(" ".join(message.split()), file=file, field=_field_name(tuple(error.key_path)))


def read_mapping_file(path: Path) -> tuple[dict, MappingFile]:
    """The mapping file at ``path`` as written (JSON) and decoded."""
    file = str(path)
    check_regular_file(path, "mapping")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EgoXDataError(f"unreadable mapping (not UTF-8 JSON): {err}", file=file) from None
    try:
        return raw, draccus.decode(MappingFile, raw)
    except DecodingError as err:
        raise _located(err, file) from None


# ---- the checked mapping ------------------------------------------------------------------------------------------


def _flat_names(feature: dict) -> list[str]:
    """A feature's per-dimension names: a list, a nested list (``[[...]]``) or ``{"motors": [...]}``."""
    names = feature.get("names") or []
    while isinstance(names, dict) or (isinstance(names, list) and len(names) == 1 and isinstance(names[0], list)):
        names = next(iter(names.values()), []) if isinstance(names, dict) else names[0]
    return [str(n) for n in names] if isinstance(names, list) else []


def resolve_columns(columns: list, feature: str, features: dict, where: str, file: str) -> np.ndarray:
    """Column indices of ``columns`` (names from the feature's ``names`` or integer indices) in ``feature``;
    ``null`` (absent from the source) resolves to :data:`ABSENT`."""
    names, size = _flat_names(features[feature]), int(features[feature]["shape"][0])
    out = []
    for position, column in enumerate(columns):
        if column is None:
            out.append(ABSENT)
        elif isinstance(column, str):
            if column not in names:
                raise EgoXDataError(
                    f"no column named {column!r} in {feature}; its names are {names}", file=file, field=where
                )
            out.append(names.index(column))
        elif isinstance(column, int) and not isinstance(column, bool) and 0 <= column < size:
            out.append(column)
        else:
            raise EgoXDataError(
                f"entry {position} ({json.dumps(column)}) is not a column name, an index below {size} or null",
                file=file,
                field=where,
            )
    return np.asarray(out, dtype=np.int64)


def per_column(value: Any, count: int, file: str, where: str) -> np.ndarray:
    """A group's ``scale`` or ``offset``: one finite number for every column, or a list with one per column."""
    values = value if isinstance(value, list) else [value] * count
    if len(values) != count:
        raise EgoXDataError(f"{len(values)} entries for {count} columns", file=file, field=where)
    return np.array([check_number(v, file, f"{where}[{i}]") for i, v in enumerate(values)], dtype=np.float64)


@dataclass
class JointGroup:
    """Source columns of one joint slot, the model joints they drive and the unit conversion.

    A state column of :data:`ABSENT` is a joint the source lacks: its slot dimension is stored masked and its
    model joints are held at its ``offset``; an absent action column uses the state value."""

    state_columns: np.ndarray
    action_columns: np.ndarray | None
    model_joints: list[list[tuple[str, float, float]]]  # per column: (model joint, ratio, offset)
    scale: np.ndarray
    offset: np.ndarray

    @property
    def present(self) -> np.ndarray:
        """Per column: whether the source has it."""
        return self.state_columns != ABSENT

    def values(self, state: np.ndarray, action: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(state values, commanded values)`` in model units for one frame."""
        current = np.where(self.present, state[np.maximum(self.state_columns, 0)] * self.scale, 0.0) + self.offset
        if action is None or self.action_columns is None:
            return current, current
        commanded = action[np.maximum(self.action_columns, 0)] * self.scale + self.offset
        return current, np.where(self.action_columns != ABSENT, commanded, current)


@dataclass(frozen=True)
class FrameEndEffector:
    """An EE pose (and keypoints) from forward kinematics: model frame names."""

    frame: str
    keypoints: list[str] | None


@dataclass(frozen=True)
class ColumnEndEffector:
    """An EE pose read from source columns, in F_u: the column indices in the state and the action (None: not
    commanded)."""

    format: str
    state: np.ndarray
    action: np.ndarray | None


@dataclass
class RobotMapping:
    """A parsed, checked mapping file (see the module docstring)."""

    file: str
    raw: dict
    spec: EmbodimentSpec
    camera: str
    state_key: str
    action_key: str
    action_source: str
    task: str | None
    model: str | Path | None
    fu_frame: str | None
    fu_forward: np.ndarray | None  # None: the default of the frame's kind
    groups: dict[str, JointGroup] = field(default_factory=dict)
    ee: dict[str, FrameEndEffector | ColumnEndEffector] = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path, embodiment: str, features: dict) -> RobotMapping:
        """Read a mapping file and check it against the source's ``features`` (``meta/info.json``); every problem
        raises an EgoXDataError naming the mapping file and the field."""
        path = Path(path)
        file = str(path)
        raw, parsed = read_mapping_file(path)
        spec = get_embodiment(embodiment)
        cameras = sorted(key for key, ft in features.items() if ft.get("dtype") in ("video", "image"))
        if parsed.camera not in cameras:
            raise EgoXDataError(
                f"{parsed.camera!r} is not a camera of the source dataset; its cameras are {cameras}",
                file=file,
                field="camera",
            )
        vectors = sorted(key for key, ft in features.items() if len(ft.get("shape", ())) == 1)
        for key, name in ((parsed.state_key, "state_key"), (parsed.action_key, "action_key")):
            if key not in vectors:
                raise EgoXDataError(
                    f"{key!r} is not a vector feature of the source dataset; its vector features are {vectors}",
                    file=file,
                    field=name,
                )
        fu_forward = None
        if parsed.fu_forward is not None:
            if len(parsed.fu_forward) != 3:
                raise EgoXDataError(f"must be 3 numbers, got {parsed.fu_forward}", file=file, field="fu_forward")
            fu_forward = np.array(parsed.fu_forward)
            if not np.linalg.norm(fu_forward) > 0:
                raise EgoXDataError("the viewing axis is the zero vector", file=file, field="fu_forward")
        model = _model_source(parsed.model, path.parent, file)
        if parsed.fu_frame is not None and model is None:
            raise EgoXDataError("fu_frame needs a 'model'", file=file, field="fu_frame")
        mapping = cls(
            file=file,
            raw=raw,
            spec=spec,
            camera=parsed.camera,
            state_key=parsed.state_key,
            action_key=parsed.action_key,
            action_source=parsed.action_source,
            task=parsed.task or None,
            model=model,
            fu_frame=parsed.fu_frame,
            fu_forward=fu_forward,
        )
        for slot, expected in (("robot_joints", spec.joint_names), ("ee_joints", spec.ee_joint_names)):
            group = getattr(parsed, slot)
            if group is None and expected:
                raise EgoXDataError(f"{spec.name} has {slot} {list(expected)}: map them", file=file, field=slot)
            if group is not None:
                if len(group.columns) != len(expected):
                    raise EgoXDataError(
                        f"{len(group.columns)} columns, but {spec.name} has {len(expected)}: {list(expected)}",
                        file=file,
                        field=f"{slot}.columns",
                    )
                mapping.groups[slot] = _joint_group(group, slot, mapping, features)
        if parsed.body_joints is not None:
            body = parsed.body_joints
            if not body.columns or len(body.model_joints) != len(body.columns):
                raise EgoXDataError("columns and one model joint per column", file=file, field=BODY_JOINTS)
            mapping.groups[BODY_JOINTS] = _joint_group(body, BODY_JOINTS, mapping, features)
            if not mapping.groups[BODY_JOINTS].present.all():
                raise EgoXDataError("body joints cannot be absent (null)", file=file, field=f"{BODY_JOINTS}.columns")
        for side in spec.sides:
            entry = getattr(parsed.ee, side)
            if entry is None:
                raise EgoXDataError(f"{spec.name} has a {side} end effector: map it", file=file, field=f"ee.{side}")
            mapping.ee[side] = _end_effector(entry, f"ee.{side}", mapping, features)
        return mapping


def _joint_group(group: JointColumns, slot: str, mapping: RobotMapping, features: dict) -> JointGroup:
    file, count = mapping.file, len(group.columns)
    action_columns = group.columns if group.action_columns is SAME_AS_COLUMNS else group.action_columns
    if group.model_joints and len(group.model_joints) != count:
        raise EgoXDataError("one entry per column", file=file, field=f"{slot}.model_joints")
    if action_columns is not None and len(action_columns) != count:
        raise EgoXDataError(
            f"{len(action_columns)} entries for {count} columns", file=file, field=f"{slot}.action_columns"
        )
    return JointGroup(
        state_columns=resolve_columns(group.columns, mapping.state_key, features, f"{slot}.columns", file),
        action_columns=None
        if action_columns is None
        else resolve_columns(action_columns, mapping.action_key, features, f"{slot}.action_columns", file),
        model_joints=[[(law.joint, law.ratio, law.offset) for law in laws] for laws in group.model_joints]
        or [[] for _ in range(count)],
        scale=per_column(group.scale, count, file, f"{slot}.scale"),
        offset=per_column(group.offset, count, file, f"{slot}.offset"),
    )


def _end_effector(
    entry: EndEffectorSource, where: str, mapping: RobotMapping, features: dict
) -> FrameEndEffector | ColumnEndEffector:
    file, spec = mapping.file, mapping.spec
    if entry.frame is not None:
        if mapping.model is None:
            raise EgoXDataError("an EE frame needs a 'model'", file=file, field=f"{where}.frame")
        if entry.keypoints is not None and len(entry.keypoints) != spec.num_keypoints:
            raise EgoXDataError(
                f"{entry.keypoints!r} is not a list of {spec.num_keypoints} frames: {list(spec.keypoint_names)}",
                file=file,
                field=f"{where}.keypoints",
            )
        return FrameEndEffector(entry.frame, entry.keypoints)
    size = POSE_FORMATS[entry.format]
    if len(entry.state_columns) != size:
        raise EgoXDataError(
            f"{list(entry.state_columns)!r}: {size} columns for format {entry.format}",
            file=file,
            field=f"{where}.state_columns",
        )
    state = resolve_columns(entry.state_columns, mapping.state_key, features, f"{where}.state_columns", file)
    action = None
    if entry.action_columns is not None:
        action = resolve_columns(entry.action_columns, mapping.action_key, features, f"{where}.action_columns", file)
    for name, resolved in (("state_columns", state), ("action_columns", action)):
        if resolved is not None and (len(resolved) != size or (resolved == ABSENT).any()):
            raise EgoXDataError(
                f"{size} columns, none null, for format {entry.format}", file=file, field=f"{where}.{name}"
            )
    return ColumnEndEffector(entry.format, state, action)


def _model_source(model: str | None, base: Path, file: str) -> str | Path | None:
    """A mapping's ``model``: a file relative to the mapping's directory, or ``egox:<embodiment>`` as is."""
    if not model:
        return None
    if model.startswith(EGOX_MODEL_PREFIX):
        return model
    path = base / model
    if not path.is_file():
        raise EgoXDataError(f"model file {path} does not exist or is not a regular file", file=file, field="model")
    return path
