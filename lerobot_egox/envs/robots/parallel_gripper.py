"""A parallel-jaw gripper built from boxes: two fingers sliding symmetrically, squeezing with bounded force.

Gripper frame (the EE frame, see :class:`~lerobot_egox.envs.robot.EndEffector`): origin at the centre of the palm
face, z along the fingers (the approach direction), x the closing direction (finger ``a`` on +x, finger ``b`` on
-x). One actuated slide joint ``<prefix>gripper`` is the opening of each finger from the centre (0 = closed,
``max_opening`` = open); finger ``b`` follows it through a joint equality. The EE link keypoints are the centres of
the two finger pads (``<prefix>finger_a_contact``, ``<prefix>finger_b_contact``).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import Coupling

PAD = 'condim="4" friction="1.5 0.02 0.002" solref="0.01 1" priority="1"'


@dataclass(frozen=True)
class GripperSize:
    """Dimensions in metres: finger length along z, finger half thickness (x) and half width (y), maximum
    opening of each finger from the centre, palm half extents, and the squeezing force limit in newtons."""

    finger_length: float = 0.055
    finger_half_thickness: float = 0.006
    finger_half_width: float = 0.014
    max_opening: float = 0.045
    palm_half: tuple[float, float, float] = (0.06, 0.025, 0.015)
    force: float = 40.0

    @property
    def pad_depth(self) -> float:
        """Distance from the palm face to the pad centres along z: a grasped object's centre sits there."""
        return 0.7 * self.finger_length


def joint_names(prefix: str = "") -> tuple[str, str]:
    """(actuated opening joint, coupled finger-b joint)."""
    return f"{prefix}gripper", f"{prefix}gripper_b"


def keypoint_sites(prefix: str = "") -> tuple[str, str]:
    return f"{prefix}finger_a_contact", f"{prefix}finger_b_contact"


def gripper_xml(prefix: str = "", size: GripperSize = GripperSize(), rgba: str = "0.25 0.25 0.28 1") -> str:
    """The gripper's geoms and bodies, to be placed inside the wrist body (the gripper frame is that body's)."""
    lead, follow = joint_names(prefix)
    site_a, site_b = keypoint_sites(prefix)
    px, py, pz = size.palm_half
    t, w, half_len = size.finger_half_thickness, size.finger_half_width, size.finger_length / 2
    finger = f'type="box" size="{t} {w} {half_len}" pos="{t} 0 {half_len}" rgba="{rgba}" mass="0.03" {PAD}'
    joint = f'type="slide" range="0 {size.max_opening}" armature="0.01" damping="2"'
    return (
        f'<geom name="{prefix}gripper_palm" type="box" pos="0 0 {-pz}" size="{px} {py} {pz}" rgba="{rgba}" '
        f'mass="0.2" {PAD}/>'
        f'<site name="{prefix}gripper_site" size="0.006" rgba="0 1 1 1"/>'
        f'<body name="{prefix}finger_a" gravcomp="1"><joint name="{lead}" axis="1 0 0" {joint}/>'
        f'<geom name="{prefix}finger_a" {finger}/>'
        f'<site name="{site_a}" pos="0 0 {size.pad_depth}" size="0.004" rgba="1 0.8 0 1"/></body>'
        f'<body name="{prefix}finger_b" quat="0 0 0 1" gravcomp="1"><joint name="{follow}" axis="1 0 0" {joint}/>'
        f'<geom name="{prefix}finger_b" {finger}/>'
        f'<site name="{site_b}" pos="0 0 {size.pad_depth}" size="0.004" rgba="1 0.8 0 1"/></body>'
    )


def actuator_xml(prefix: str = "", size: GripperSize = GripperSize(), kp: float = 800.0) -> str:
    """A force-limited position servo on the opening joint: a closed set-point on an object squeezes it (with
    ``kp`` times the remaining opening, up to the force limit)."""
    lead, _ = joint_names(prefix)
    return mjcf.position_servo(lead, kp, (0, size.max_opening), (-size.force, size.force))


def coupling(prefix: str = "") -> tuple[Coupling, ...]:
    """The :attr:`EndEffector.coupled` entry: finger b mirrors finger a."""
    lead, follow = joint_names(prefix)
    return (Coupling(follow, lead, 1.0, 0.0),)


def postures(size: GripperSize = GripperSize()) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(open, closed) opening-joint postures."""
    return (size.max_opening,), (0.0,)


def contact_exclude_xml(prefix: str = "") -> str:
    """Contact exclusions (inside ``<contact>``): the two fingers touch each other when closed on nothing."""
    return mjcf.excludes([(f"{prefix}finger_a", f"{prefix}finger_b")])
