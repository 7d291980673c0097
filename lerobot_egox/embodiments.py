"""The embodiment registry: one spec per embodiment says which EgoX slots it fills and what their dimensions mean.

Adding an embodiment is adding one :class:`EmbodimentSpec` to :data:`EMBODIMENTS` with the next free id (or, from
outside this package, :func:`add_embodiment`). Ids are part of the data contract: never renumber an existing
embodiment. A simulated embodiment is then registered with its robot model in
:mod:`lerobot_egox.envs.registration` under the same name (see ``docs/extending.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from lerobot_egox import layout

HUMAN = "human"  # the embodiment of human demonstrations
# The robot hands a human's fingertips can be retargeted to (lerobot_egox.hand_retargeting).
RETARGET_HANDS = ("g1", "xarm7")
BIMANUAL = "bimanual"
RIGHT = "right"
LEFT = "left"


@dataclass(frozen=True)
class EmbodimentSpec:
    """What one embodiment provides in the EgoX layout.

    ``joint_names`` fill the first entries of the padded ``robot_joints`` slot, ``ee_joint_names`` those of
    ``ee_joints`` (hand or gripper joints, left side first for bimanual embodiments). ``keypoint_names`` are the
    EE link keypoints, in the EE frame, filling the first entries of each active side's keypoint slot.
    ``retargeted_state_slots`` are state slots the embodiment does not have itself but a converter may fill by
    retargeting onto another embodiment (a human's hands as a robot hand's ``ee_joints``): they are valid only
    where the data says so, and not part of :meth:`slot_sizes` or the structural masks.
    """

    name: str
    id: int
    handedness: str
    keypoint_names: tuple[str, ...]
    joint_names: tuple[str, ...] = ()
    ee_joint_names: tuple[str, ...] = ()
    body_pose_action: bool = False
    keypoint_action: bool = True
    retargeted_state_slots: tuple[str, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        if self.handedness not in (BIMANUAL, RIGHT, LEFT):
            raise ValueError(f"{self.name}: handedness must be bimanual, right or left, got {self.handedness!r}")
        for what, names, limit in (
            ("keypoint_names", self.keypoint_names, layout.MAX_KEYPOINTS),
            ("joint_names", self.joint_names, layout.ROBOT_JOINT_DIM),
            ("ee_joint_names", self.ee_joint_names, layout.EE_JOINT_DIM),
        ):
            if len(names) > limit:
                raise ValueError(f"{self.name}: {len(names)} {what} exceed the layout's {limit}")

    @property
    def sides(self) -> tuple[str, ...]:
        return layout.SIDES if self.handedness == BIMANUAL else (self.handedness,)

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoint_names)

    def slot_sizes(self, vector_key: str) -> dict[str, int]:
        """Slot name -> number of leading dimensions this embodiment fills, for the slots it has."""
        sizes: dict[str, int] = {"body_pose": layout.POSE_DIM}
        for side in self.sides:
            sizes[f"{side}_ee_pose"] = layout.POSE_DIM
            if self.num_keypoints:
                sizes[f"{side}_ee_keypoints"] = 3 * self.num_keypoints
        if vector_key == layout.STATE_KEY:
            if self.joint_names:
                sizes["robot_joints"] = len(self.joint_names)
            if self.ee_joint_names:
                sizes["ee_joints"] = len(self.ee_joint_names)
            return sizes
        if not self.body_pose_action:
            del sizes["body_pose"]
        if not self.keypoint_action:
            sizes = {k: v for k, v in sizes.items() if not k.endswith("_keypoints")}
        return sizes

    def structural_mask(self, vector_key: str) -> np.ndarray:
        """Float32 0/1 mask of the dimensions this embodiment can ever fill in ``observation.state`` or ``action``."""
        vector = layout.VECTORS[vector_key]
        mask = np.zeros(vector.size, dtype=np.float32)
        for slot, size in self.slot_sizes(vector_key).items():
            start = vector.offsets[slot].start
            mask[start : start + size] = 1.0
        return mask

    def fillable_mask(self, vector_key: str) -> np.ndarray:
        """The structural mask plus every dimension of the retargeted state slots: what data may mark valid."""
        mask = self.structural_mask(vector_key)
        if vector_key == layout.STATE_KEY:
            for slot in self.retargeted_state_slots:
                mask[layout.STATE.offsets[slot]] = 1.0
        return mask

    @cached_property
    def state_mask(self) -> np.ndarray:
        return self.structural_mask(layout.STATE_KEY)

    @cached_property
    def action_mask(self) -> np.ndarray:
        return self.structural_mask(layout.ACTION_KEY)

    def describe(self) -> dict:
        """JSON-able description written into ``meta/egox.json``."""
        return {
            "id": self.id,
            "handedness": self.handedness,
            "keypoint_names": list(self.keypoint_names),
            "joint_names": list(self.joint_names),
            "ee_joint_names": list(self.ee_joint_names),
            "state_slots": self.slot_sizes(layout.STATE_KEY),
            "action_slots": self.slot_sizes(layout.ACTION_KEY),
            "description": self.description,
        }


def _sided(sides: tuple[str, ...], names: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(f"{side}_{name}" for side in sides for name in names)


_FINGERTIPS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
_G1_ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
_G1_HAND = ("thumb_yaw", "thumb_pitch", "index", "middle", "ring", "pinky")
_LEAP = (
    *(f"{finger}_{joint}" for finger in ("index", "middle", "ring") for joint in ("mcp", "rot", "pip", "dip")),
    *("thumb_cmc", "thumb_axl", "thumb_mcp", "thumb_ipl"),
)
_GO1_LEGS = tuple(f"{leg}_{j}" for leg in ("FR", "FL", "RR", "RL") for j in ("hip", "thigh", "calf"))

EMBODIMENTS: dict[str, EmbodimentSpec] = {
    spec.name: spec
    for spec in (
        EmbodimentSpec(
            name=HUMAN,
            id=0,
            handedness=BIMANUAL,
            keypoint_names=_FINGERTIPS,
            body_pose_action=True,
            retargeted_state_slots=("ee_joints",),
            description="Egocentric human: head-camera egomotion as body pose, tracked wrists and fingertips.",
        ),
        EmbodimentSpec(
            name="g1",
            id=1,
            handedness=BIMANUAL,
            keypoint_names=_FINGERTIPS,
            joint_names=("waist_yaw", "waist_roll", "waist_pitch", *_sided(("left", "right"), _G1_ARM)),
            ee_joint_names=_sided(("left", "right"), _G1_HAND),
            description="Unitree G1 upper body with 6-actuator Inspire-like five-finger hands; head camera.",
        ),
        EmbodimentSpec(
            name="r1lite",
            id=2,
            handedness=BIMANUAL,
            keypoint_names=("finger_a_contact", "finger_b_contact"),
            joint_names=(
                "torso_1",
                "torso_2",
                "torso_3",
                *_sided(("left", "right"), tuple(f"arm_{i}" for i in range(1, 7))),
            ),
            ee_joint_names=("left_gripper", "right_gripper"),
            body_pose_action=True,
            description="Galaxea R1 Lite: planar mobile base (body pose), 3-joint torso, two 6-DoF arms, grippers.",
        ),
        EmbodimentSpec(
            name="xarm7",
            id=3,
            handedness=RIGHT,
            keypoint_names=("thumb_tip", "index_tip", "middle_tip", "ring_tip"),
            joint_names=tuple(f"joint{i}" for i in range(1, 8)),
            ee_joint_names=_LEAP,
            description="UFactory xArm7 on a table with a 16-DoF LEAP-like four-finger hand.",
        ),
        EmbodimentSpec(
            name="locoman",
            id=4,
            handedness=RIGHT,
            keypoint_names=("finger_a_contact", "finger_b_contact"),
            joint_names=(*_GO1_LEGS, "manip_pitch", "manip_roll", "manip_yaw"),
            ee_joint_names=("right_gripper",),
            body_pose_action=True,
            description="LocoMan: Go1-like quadruped with a 3-DoF gripper manipulator on the front-right leg.",
        ),
        EmbodimentSpec(
            name="z1",
            id=5,
            handedness=RIGHT,
            keypoint_names=("tool_tip", "tool_left", "tool_right"),
            joint_names=tuple(f"joint{i}" for i in range(1, 7)),
            keypoint_action=False,
            description="Unitree Z1 on a table with a fixed, non-actuated scoop tool (no EE joints).",
        ),
    )
}

_BY_ID = {spec.id: spec for spec in EMBODIMENTS.values()}
assert len(_BY_ID) == len(EMBODIMENTS), "embodiment ids must be unique"


def add_embodiment(spec: EmbodimentSpec) -> None:
    """Add a spec to the registry; ValueError if its name or id is taken (the next free id: :func:`next_free_id`)."""
    if spec.name in EMBODIMENTS:
        raise ValueError(f"embodiment name {spec.name!r} is taken")
    if spec.id in _BY_ID:
        raise ValueError(
            f"embodiment id {spec.id} is taken by {_BY_ID[spec.id].name!r}; the next free id is {next_free_id()}"
        )
    EMBODIMENTS[spec.name] = spec
    _BY_ID[spec.id] = spec


def next_free_id() -> int:
    """The id a new embodiment gets: one more than the largest registered."""
    return max(_BY_ID) + 1


def get_embodiment(name: str) -> EmbodimentSpec:
    """The spec of a registered embodiment, or a ValueError listing the known ones."""
    try:
        return EMBODIMENTS[name]
    except KeyError:
        raise ValueError(f"unknown embodiment {name!r}; known: {sorted(EMBODIMENTS)}") from None


def embodiment_by_id(embodiment_id: int) -> EmbodimentSpec:
    """The spec with this registry id, or a ValueError."""
    try:
        return _BY_ID[int(embodiment_id)]
    except KeyError:
        raise ValueError(f"unknown embodiment id {embodiment_id}; known: {sorted(_BY_ID)}") from None
