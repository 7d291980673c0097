"""What every simulated embodiment provides: its MJCF fragment, its arms and end effectors, its main camera.

A :class:`RobotModel` is pure description (names, XML, postures); :mod:`lerobot_egox.envs.controller` turns EgoX
actions into actuator targets for any of them and :mod:`lerobot_egox.envs.scene` assembles it with a task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_egox.embodiments import EmbodimentSpec
from lerobot_egox.geometry import quat_from_matrix

TABLE_HEIGHT = 0.75  # world z of the table top, metres


@dataclass(frozen=True)
class EndEffector:
    """One arm and its end effector.

    ``arm_joints`` are moved by IK toward the EE pose target at site ``ee_site``; ``ee_joints`` (hand or gripper,
    in the embodiment spec's order for this side) are set from EE link keypoint targets; ``keypoint_sites`` are
    the sites whose positions in the EE frame are the EE link keypoints (spec order). ``grasp_offset`` is the EE
    height of the palm above a grasped object's centre in a top-down grasp, used by experts.
    """

    side: str
    arm_joints: tuple[str, ...]
    ee_site: str
    keypoint_sites: tuple[str, ...]
    ee_joints: tuple[str, ...] = ()
    open_posture: tuple[float, ...] = ()
    closed_posture: tuple[float, ...] = ()
    grasp_depth: float = 0.0


@dataclass(frozen=True)
class RobotModel:
    """An embodiment as built in MuJoCo.

    ``worldbody`` is MJCF placed inside ``<worldbody>``; ``actuators`` inside ``<actuator>``; ``extra`` at the
    top level (contact exclusions, equalities). Every actuator is a position servo named after its joint.
    ``home`` maps joint names to their initial angles. ``camera`` is the main (egocentric) camera. ``tool_body``
    names a rigid tool body of the robot that a task uses in place of a free object (Z1's scoop), if any.
    """

    spec: EmbodimentSpec
    worldbody: str
    actuators: str
    end_effectors: tuple[EndEffector, ...]
    home: dict[str, float]
    camera: str = "main"
    extra: str = ""
    tool_body: str = ""

    def effector(self, side: str) -> EndEffector:
        for ee in self.end_effectors:
            if ee.side == side:
                return ee
        raise KeyError(f"{self.spec.name} has no {side} end effector")

    @property
    def actuated_joints(self) -> tuple[str, ...]:
        out: list[str] = []
        for ee in self.end_effectors:
            out += [*ee.arm_joints, *ee.ee_joints]
        return tuple(out)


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
