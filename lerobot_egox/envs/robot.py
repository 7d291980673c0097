"""What every simulated embodiment provides: its MJCF fragment, its arms and end effectors, its main camera.

A :class:`RobotModel` is pure description (names, XML, postures); :mod:`lerobot_egox.envs.controller` turns EgoX
actions into actuator targets for any of them and :mod:`lerobot_egox.envs.scene` assembles it with a task.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from lerobot_egox.embodiments import EmbodimentSpec
from lerobot_egox.geometry import quat_from_matrix

TABLE_HEIGHT = 0.75  # world z of the table top, metres


class Coupling(NamedTuple):
    """A passive joint that follows an EE joint: ``q_follower = offset + ratio * q_leader``. The MJCF holds it with
    a joint equality (:func:`coupling_xml`); resets and the controller's kinematics use
    :meth:`follower_position`."""

    follower: str
    leader: str
    ratio: float
    offset: float = 0.0

    def follower_position(self, q_leader: float) -> float:
        return self.offset + self.ratio * q_leader


@dataclass(frozen=True)
class EndEffector:
    """One arm and its end effector.

    ``arm_joints`` are moved by IK toward the EE pose target at site ``ee_site``; ``ee_joints`` (hand or gripper,
    in the embodiment spec's order for this side) are set from EE link keypoint targets; ``keypoint_sites`` are
    the sites whose positions in the EE frame are the EE link keypoints (spec order). ``coupled`` lists the
    passive joints that follow an EE joint (:class:`Coupling`). ``grasp_depth`` is the EE height above a grasped
    object's centre in a top-down grasp, used by experts.

    EE frame convention, shared by every embodiment so that experts work on all of them: z is the approach
    direction (it points down in a top-down grasp: out of a palm, along a gripper's fingers), x is the closing
    direction (a thumb toward the fingers, one jaw toward the other) or, for a tool, its forward direction.
    """

    side: str
    arm_joints: tuple[str, ...]
    ee_site: str
    keypoint_sites: tuple[str, ...]
    ee_joints: tuple[str, ...] = ()
    open_posture: tuple[float, ...] = ()
    closed_posture: tuple[float, ...] = ()
    coupled: tuple[Coupling, ...] = ()
    grasp_depth: float = 0.0


@dataclass(frozen=True)
class RobotModel:
    """An embodiment as built in MuJoCo.

    ``worldbody`` is MJCF placed inside ``<worldbody>``; ``actuators`` inside ``<actuator>``; ``extra`` at the
    top level (contact exclusions, equalities). Every actuator is a position servo named after its joint.
    ``home`` maps joint names to their initial angles. ``camera`` is the main (egocentric) camera. ``tool_body``
    names a rigid tool body of the robot that a task uses in place of a free object (Z1's scoop), if any.

    ``body_joints`` are the actuated joints outside the arms and end effectors (mobile base, trunk, torso, waist,
    head, legs); the IK moves them too, except ``held_joints``, which it keeps at ``home``. For an embodiment
    with a body-pose action, ``body_frame`` names the MJCF body that carries the main camera rigidly (F_u moves
    with it: it may translate and turn about the vertical, not tilt); the controller moves it to the body-pose
    target. ``table_near_edge`` is the world x of the table's near edge: robots standing on the floor need the
    table to start close to them.
    """

    spec: EmbodimentSpec
    worldbody: str
    actuators: str
    end_effectors: tuple[EndEffector, ...]
    home: dict[str, float]
    camera: str = "main"
    extra: str = ""
    tool_body: str = ""
    body_joints: tuple[str, ...] = ()
    held_joints: tuple[str, ...] = ()
    body_frame: str = ""
    table_near_edge: float = -0.15

    def effector(self, side: str) -> EndEffector:
        for ee in self.end_effectors:
            if ee.side == side:
                return ee
        raise KeyError(f"{self.spec.name} has no {side} end effector")

    @property
    def actuated_joints(self) -> tuple[str, ...]:
        out: list[str] = list(self.body_joints)
        for ee in self.end_effectors:
            out += [*ee.arm_joints, *ee.ee_joints]
        return tuple(out)


def coupling_xml(effectors: tuple[EndEffector, ...]) -> str:
    """MJCF joint equalities for the coupled (passive) joints of ``effectors``."""
    rows = [
        f'<joint joint1="{c.follower}" joint2="{c.leader}" polycoef="{c.offset} {c.ratio} 0 0 0" solref="0.005 1"/>'
        for ee in effectors
        for c in ee.coupled
    ]
    return f"<equality>{''.join(rows)}</equality>" if rows else ""


def camera_mount_xml(pos: tuple[float, float, float], target: tuple[float, float, float], fovy: float = 70) -> str:
    """A fixed camera mount at ``pos`` whose MuJoCo camera (looking along its -z) looks at ``target``."""
    forward = np.asarray(target, dtype=float) - np.asarray(pos, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    quat = quat_from_matrix(np.stack([right, up, -forward], axis=-1))
    return (
        f'<body name="camera_mount" pos="{pos[0]} {pos[1]} {pos[2]}">'
        '<geom type="box" size="0.03 0.06 0.02" rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0"/>'
        f'<camera name="main" quat="{quat[0]:.6f} {quat[1]:.6f} {quat[2]:.6f} {quat[3]:.6f}" fovy="{fovy}"/></body>'
    )
