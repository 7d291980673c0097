"""Unitree Z1 on the table with a fixed, non-actuated scoop as its tool; the same head-height camera as the xArm7.

Joint axes z, y, y, y, z, x and offsets of the public Z1 model (+0.0585 z, +0.045 z, -0.35 x, (0.218, 0, 0.057),
+0.07 x, +0.0492 x). The tool body ``tool_scoop`` is the Scoop task's dish, rigidly mounted below and ahead of the
last link; its frame (dish floor bottom centre, x toward the open front) is the EE frame, and its front lip
centre and corners are the EE link keypoints. No EE joints. The tool does not collide with the table (the world
body): its 3 mm square lip stands for a sharp one that can slide under a cube on the table (Sort).
"""

from __future__ import annotations

import numpy as np

from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs import mjcf
from lerobot_egox.envs.dish import DISH, DISH_WALL, dish_geoms
from lerobot_egox.envs.robot import TABLE_HEIGHT, EndEffector, RobotModel, camera_mount_xml
from lerobot_egox.envs.robots.xarm7 import CAMERA_POS, CAMERA_TARGET

RANGES = {
    "joint1": (-2.618, 2.618),
    "joint2": (0.0, 2.967),
    "joint3": (-2.880, 0.0),
    "joint4": (-1.518, 1.518),
    "joint5": (-1.344, 1.344),
    "joint6": (-2.793, 2.793),
}
AXES = {
    "joint1": "0 0 1",
    "joint2": "0 1 0",
    "joint3": "0 1 0",
    "joint4": "0 1 0",
    "joint5": "0 0 1",
    "joint6": "1 0 0",
}
# Ready posture: the dish level, 0.12 m above the table, above the litter box ledge.
HOME = {"joint1": -0.065, "joint2": 2.219, "joint3": -1.609, "joint4": 0.391, "joint5": 0.035, "joint6": -0.055}
BASE_POS = (-0.12, -0.12, TABLE_HEIGHT)
TOOL_POS = (0.1, 0.0, 0.0)  # dish frame in the last link's frame ...
TOOL_PITCH = -1.0  # ... pitched so that a level dish leaves the wrist joints mid-range


def _joint(name: str) -> str:
    return mjcf.joint(name, AXES[name], RANGES[name], armature=0.05)


def _link(name: str, fromto: str, radius: float = 0.035) -> str:
    return f'<geom name="{name}" type="capsule" fromto="{fromto}" size="{radius}" rgba="0.2 0.2 0.22 1" mass="0.5"/>'


def tool_xml() -> str:
    """The scoop tool body with its EE site and keypoint sites."""
    dx, dy, dz = DISH
    c, s = np.cos(TOOL_PITCH), np.sin(TOOL_PITCH)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    link_origin = rot.T @ -np.asarray(TOOL_POS)  # the last link's origin in the tool frame
    quat = (np.cos(TOOL_PITCH / 2), 0.0, np.sin(TOOL_PITCH / 2), 0.0)
    x, y, z = TOOL_POS
    lx, _, lz = link_origin
    return (
        f'<body name="tool_scoop" pos="{x} {y} {z}" quat="{quat[0]:.6f} 0 {quat[2]:.6f} 0" gravcomp="1">'
        f"{dish_geoms('tool_scoop')}"
        f'<geom name="tool_scoop_mount" type="capsule" fromto="{-dx} 0 {DISH_WALL} {lx:.5f} 0 {lz:.5f}" size="0.01" '
        'rgba="0.3 0.55 0.8 1" mass="0.05"/>'
        '<site name="tool_site" size="0.006" rgba="0 1 1 1"/>'
        f'<site name="tool_tip" pos="{dx} 0 {2 * dz}" size="0.004"/>'
        f'<site name="tool_left" pos="{dx} {dy} {2 * dz}" size="0.004"/>'
        f'<site name="tool_right" pos="{dx} {-dy} {2 * dz}" size="0.004"/></body>'
    )


def build() -> RobotModel:
    """The Z1 + scoop tool model."""
    x, y, z = BASE_POS
    arm = (
        f'<body name="z1_base" pos="{x} {y} {z}" gravcomp="1">'
        '<geom type="cylinder" size="0.05 0.03" pos="0 0 0.03" rgba="0.2 0.2 0.22 1"/>'
        f'<body name="link1" pos="0 0 0.0585" gravcomp="1">{_joint("joint1")}{_link("l1", "0 0 -0.03 0 0 0.045")}'
        f'<body name="link2" pos="0 0 0.045" gravcomp="1">{_joint("joint2")}{_link("l2", "0 0 0 -0.35 0 0")}'
        f'<body name="link3" pos="-0.35 0 0" gravcomp="1">{_joint("joint3")}{_link("l3", "0 0 0 0.218 0 0.057", 0.03)}'
        f'<body name="link4" pos="0.218 0 0.057" gravcomp="1">{_joint("joint4")}{_link("l4", "0 0 0 0.07 0 0", 0.03)}'
        f'<body name="link5" pos="0.07 0 0" gravcomp="1">{_joint("joint5")}{_link("l5", "0 0 0 0.0492 0 0", 0.028)}'
        f'<body name="link6" pos="0.0492 0 0" gravcomp="1">{_joint("joint6")}'
        '<geom type="cylinder" size="0.03 0.01" quat="0.7071 0 0.7071 0" rgba="0.4 0.4 0.45 1" mass="0.1"/>'
        f"{tool_xml()}</body></body></body></body></body></body></body>"
    )
    actuators = "".join(mjcf.position_servo(j, 5000, RANGES[j]) for j in RANGES)
    effector = EndEffector(
        side="right",
        arm_joints=tuple(RANGES),
        ee_site="tool_site",
        keypoint_sites=("tool_tip", "tool_left", "tool_right"),
    )
    return RobotModel(
        spec=get_embodiment("z1"),
        worldbody=camera_mount_xml(CAMERA_POS, CAMERA_TARGET) + arm,
        actuators=actuators,
        end_effectors=(effector,),
        home=dict(HOME),
        extra=mjcf.contact([("z1_base", "link1"), ("link1", "link2"), ("tool_scoop", "world")]),
        tool_body="tool_scoop",
    )
