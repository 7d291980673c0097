"""A human at the table: two free-floating hands (:mod:`~lerobot_egox.envs.robots.human_hand`) and a head camera.

The head is a body moved from the world by servoed slides x, y, z and a yaw hinge (the body-pose action is the
head's egomotion); its camera (the main camera) is pitched down at the work at a fixed angle, with the eyes
0.48 m above the table and 12 cm behind its near edge. The person's arms and trunk are not modelled: each hand
hangs on its own 6-DoF wrist chain from the world, like tracked wrists in human data.
"""

from __future__ import annotations

import numpy as np

from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import TABLE_HEIGHT, RobotModel, coupling_xml
from lerobot_egox.envs.robots import human_hand

TABLE_NEAR_EDGE = 0.15
EYES = (0.03, 0.0, TABLE_HEIGHT + 0.48)
GAZE_PITCH = 0.95  # rad below the horizontal (about 54 degrees)
FOVY = 75
HOME_PALM = {"left": (0.3, 0.15, TABLE_HEIGHT + 0.22), "right": (0.3, -0.15, TABLE_HEIGHT + 0.22)}
# Head joints: (name, type, axis, range, servo stiffness).
HEAD_CHAIN = (
    ("head_x", "slide", "1 0 0", (-0.2, 0.3), 4000.0),
    ("head_y", "slide", "0 1 0", (-0.3, 0.3), 4000.0),
    ("head_z", "slide", "0 0 1", (-0.2, 0.15), 4000.0),
    ("head_yaw", "hinge", "0 0 1", (-1.3, 1.3), 400.0),
)


def head_xml() -> str:
    """The head body on its 4 joints, carrying the main camera (no geoms: the eyes see out of it)."""
    joints = "".join(
        mjcf.joint(name, axis, limits, armature=0.05, kind=kind) for name, kind, axis, limits, _ in HEAD_CHAIN
    )
    # MuJoCo cameras look along their -z with y up: x_cam = world -y, y_cam tilted forward by the pitch.
    s, c = np.sin(GAZE_PITCH), np.cos(GAZE_PITCH)
    x, y, z = EYES
    return (
        f'<body name="head" pos="{x} {y} {z}" gravcomp="1">{joints}'
        '<inertial pos="0 0 0" mass="4.5" diaginertia="0.02 0.02 0.02"/>'
        f'<camera name="main" xyaxes="0 -1 0 {s:.6f} 0 {c:.6f}" fovy="{FOVY}"/></body>'
    )


def build() -> RobotModel:
    """The human model: head camera and two hands."""
    effectors = tuple(human_hand.effector(side) for side in ("left", "right"))
    worldbody = head_xml() + "".join(human_hand.wrist_xml(side, HOME_PALM[side]) for side in ("left", "right"))
    actuators = "".join(mjcf.position_servo(name, kp, limits) for name, _, _, limits, kp in HEAD_CHAIN)
    actuators += "".join(human_hand.actuators_xml(side) for side in ("left", "right"))
    home = {name: 0.0 for name, *_ in HEAD_CHAIN}
    for ee in effectors:
        home |= dict.fromkeys(ee.arm_joints, 0.0) | dict(zip(ee.ee_joints, ee.open_posture, strict=True))
    return RobotModel(
        spec=get_embodiment("human"),
        worldbody=worldbody,
        actuators=actuators,
        end_effectors=effectors,
        home=home,
        extra=coupling_xml(effectors),
        body_joints=tuple(name for name, *_ in HEAD_CHAIN),
        body_frame="head",
        table_near_edge=TABLE_NEAR_EDGE,
    )
