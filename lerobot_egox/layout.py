"""The EgoX layout: the one source of every feature key, slot, dimension name and constant of the data contract.

Every EgoX dataset, whatever the embodiment, has the same features in the same order, so datasets of different
embodiments merge with LeRobot's own tools and any LeRobot policy can read them. Slots an embodiment does not
have are stored as 0 and masked out by the per-dimension masks.

Poses are ``xyz + 6D rotation`` (the first two columns of the rotation matrix, column 0 then column 1), all in
the unified egocentric frame F_u (gravity-aligned, attached to the main camera's body, x forward, y left, z up).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

SCHEMA_VERSION = 1
ROBOT_TYPE = "egox"
FPS = 15
DEFAULT_IMAGE_SIZE = (96, 96)  # (height, width)
MIN_VIDEO_SIZE = 32  # smaller frames crash the default AV1 encoder (SVT-AV1)
FRAME_CONVENTION = (
    "F_u: gravity-aligned frame attached to the main camera's carrying body; x forward, y left, z up. "
    "EE poses are in the current F_u; the body pose is the camera-carrying body relative to F_u at episode start. "
    "Poses are xyz + 6D rotation (rotation-matrix column 0 then column 1). EE link keypoints are in the EE frame."
)

POSE_DIM = 9  # xyz + 6D rotation
MAX_KEYPOINTS = 5  # per end effector
ROBOT_JOINT_DIM = 24
EE_JOINT_DIM = 24

IMAGE_KEY = "observation.images.main"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
STATE_MASK_KEY = "observation.state_mask"
ACTION_MASK_KEY = "observation.action_mask"
EMBODIMENT_ID_KEY = "observation.embodiment_id"
EGOX_META_FILE = "meta/egox.json"

SIDES = ("left", "right")
POSE_COMPONENTS = ("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21")


@dataclass(frozen=True)
class Slot:
    """A named, contiguous block of dimensions inside ``observation.state`` or ``action``."""

    name: str
    kind: str  # "pose", "keypoints", "joints"
    dim_names: tuple[str, ...]

    @property
    def size(self) -> int:
        return len(self.dim_names)


def _pose_slot(name: str) -> Slot:
    return Slot(name, "pose", tuple(f"{name}.{c}" for c in POSE_COMPONENTS))


def _keypoint_slot(name: str) -> Slot:
    dims = tuple(f"{name}.kp{i}.{axis}" for i in range(MAX_KEYPOINTS) for axis in "xyz")
    return Slot(name, "keypoints", dims)


def _joint_slot(name: str, size: int) -> Slot:
    return Slot(name, "joints", tuple(f"{name}.{i:02d}" for i in range(size)))


@dataclass(frozen=True)
class Vector:
    """An ordered set of slots forming one flat float32 feature (``observation.state`` or ``action``)."""

    key: str
    slots: tuple[Slot, ...]

    @cached_property
    def offsets(self) -> dict[str, slice]:
        out, start = {}, 0
        for slot in self.slots:
            out[slot.name] = slice(start, start + slot.size)
            start += slot.size
        return out

    @cached_property
    def names(self) -> list[str]:
        return [n for slot in self.slots for n in slot.dim_names]

    @property
    def size(self) -> int:
        return len(self.names)

    def slot(self, name: str) -> Slot:
        for slot in self.slots:
            if slot.name == name:
                return slot
        raise KeyError(f"{self.key} has no slot {name!r}; slots are {[s.name for s in self.slots]}")

    def split(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """Split a ``(..., size)`` array into its slots."""
        return {name: vector[..., sl] for name, sl in self.offsets.items()}


STATE = Vector(
    STATE_KEY,
    (
        _pose_slot("body_pose"),
        _pose_slot("left_ee_pose"),
        _pose_slot("right_ee_pose"),
        _keypoint_slot("left_ee_keypoints"),
        _keypoint_slot("right_ee_keypoints"),
        _joint_slot("robot_joints", ROBOT_JOINT_DIM),
        _joint_slot("ee_joints", EE_JOINT_DIM),
    ),
)

ACTION = Vector(
    ACTION_KEY,
    (
        _pose_slot("body_pose"),
        _pose_slot("left_ee_pose"),
        _pose_slot("right_ee_pose"),
        _keypoint_slot("left_ee_keypoints"),
        _keypoint_slot("right_ee_keypoints"),
    ),
)

VECTORS = {STATE_KEY: STATE, ACTION_KEY: ACTION}
MASK_KEYS = {STATE_KEY: STATE_MASK_KEY, ACTION_KEY: ACTION_MASK_KEY}


def features(image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, use_videos: bool = True) -> dict[str, dict]:
    """The LeRobotDataset feature spec of an EgoX dataset with images of ``(height, width)``."""
    height, width = image_size
    return {
        IMAGE_KEY: {
            "dtype": "video" if use_videos else "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        },
        STATE_KEY: {"dtype": "float32", "shape": (STATE.size,), "names": STATE.names},
        ACTION_KEY: {"dtype": "float32", "shape": (ACTION.size,), "names": ACTION.names},
        STATE_MASK_KEY: {"dtype": "float32", "shape": (STATE.size,), "names": STATE.names},
        ACTION_MASK_KEY: {"dtype": "float32", "shape": (ACTION.size,), "names": ACTION.names},
        EMBODIMENT_ID_KEY: {"dtype": "int64", "shape": (1,), "names": ["embodiment_id"]},
    }


def embodiment_stats_key(feature_key: str, embodiment: str) -> str:
    """Top-level ``meta/stats.json`` key holding one embodiment's statistics of a feature (survives merging)."""
    return f"{feature_key}@{embodiment}"


def layout_description() -> dict:
    """A JSON-able description of the slot layout, written to ``meta/egox.json``."""
    return {
        key: [{"name": s.name, "kind": s.kind, "start": vec.offsets[s.name].start, "size": s.size} for s in vec.slots]
        for key, vec in VECTORS.items()
    }
