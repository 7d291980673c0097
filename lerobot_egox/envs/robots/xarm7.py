"""UFactory xArm7 on the table with a LEAP-like hand; a fixed head-height camera behind the arm is the main camera.

Link offsets follow the public xArm7 model (d1 0.267, d3 0.293, a3 0.0525, a4 0.0775, d5 0.3425, a6 0.076,
d7 0.097; every joint about its local z).
"""

from __future__ import annotations

from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import TABLE_HEIGHT, EndEffector, RobotModel, camera_mount_xml
from lerobot_egox.envs.robots import leap_hand

RANGES = {
    "joint1": (-6.283, 6.283),
    "joint2": (-2.059, 2.094),
    "joint3": (-6.283, 6.283),
    "joint4": (-0.192, 3.927),
    "joint5": (-6.283, 6.283),
    "joint6": (-1.693, 3.142),
    "joint7": (-6.283, 6.283),
}
# Ready posture: palm about 0.3 m in front of the base, 0.25 m above the table, facing down, fingers forward.
HOME = {"joint1": 0.0, "joint2": 0.05, "joint3": 0.0, "joint4": 1.05, "joint5": 0.0, "joint6": 1.0, "joint7": 0.0}
BASE_POS = (0.0, -0.12, TABLE_HEIGHT)
CAMERA_POS = (0.0, 0.3, TABLE_HEIGHT + 0.58)
CAMERA_TARGET = (0.46, -0.02, TABLE_HEIGHT)


def _joint(name: str) -> str:
    return mjcf.joint(name, "0 0 1", RANGES[name], armature=0.05)


def _link(name: str, fromto: str, radius: float = 0.045) -> str:
    return f'<geom name="{name}" type="capsule" fromto="{fromto}" size="{radius}" rgba="0.92 0.92 0.94 1" mass="0.6"/>'


def build() -> RobotModel:
    """The xArm7 + LEAP-like hand model."""
    x, y, z = BASE_POS
    arm = (
        f'<body name="link_base" pos="{x} {y} {z}" gravcomp="1">'
        '<geom type="cylinder" size="0.06 0.06" pos="0 0 0.06" rgba="0.9 0.9 0.92 1"/>'
        f'<body name="link1" pos="0 0 0.267" gravcomp="1">{_joint("joint1")}{_link("l1", "0 0 -0.15 0 0 0")}'
        f'<body name="link2" quat="1 -1 0 0" gravcomp="1">{_joint("joint2")}{_link("l2", "0 0 0 0 -0.293 0")}'
        f'<body name="link3" pos="0 -0.293 0" quat="1 1 0 0" gravcomp="1">{_joint("joint3")}'
        f"{_link('l3', '0 0 0 0.0525 0 0', 0.04)}"
        f'<body name="link4" pos="0.0525 0 0" quat="1 1 0 0" gravcomp="1">{_joint("joint4")}'
        f"{_link('l4', '0 0 0 0.0775 -0.3425 0', 0.04)}"
        f'<body name="link5" pos="0.0775 -0.3425 0" quat="1 1 0 0" gravcomp="1">{_joint("joint5")}'
        '<geom type="sphere" size="0.04" rgba="0.92 0.92 0.94 1" mass="0.5"/>'
        f'<body name="link6" quat="1 1 0 0" gravcomp="1">{_joint("joint6")}{_link("l6", "0 0 0 0.076 0.097 0", 0.035)}'
        f'<body name="link7" pos="0.076 0.097 0" quat="1 -1 0 0" gravcomp="1">{_joint("joint7")}'
        '<geom type="cylinder" size="0.035 0.015" pos="0 0 0.015" rgba="0.5 0.5 0.55 1" mass="0.2"/>'
        f'<body name="hand" pos="0 0 {0.03 + 2 * leap_hand.PALM_HALF[2]}" gravcomp="1">{leap_hand.hand_xml()}</body>'
        "</body></body></body></body></body></body></body></body>"
    )
    actuators = "".join(mjcf.position_servo(j, 4000, RANGES[j]) for j in RANGES)
    actuators += leap_hand.actuators_xml()
    hand_joints = leap_hand.joint_names()
    effector = EndEffector(
        side="right",
        arm_joints=tuple(RANGES),
        ee_site="palm_site",
        keypoint_sites=("thumb_tip", "index_tip", "middle_tip", "ring_tip"),
        ee_joints=hand_joints,
        open_posture=leap_hand.posture(closed=False),
        closed_posture=leap_hand.posture(closed=True),
        grasp_depth=0.085,
    )
    home = dict(HOME) | dict(zip(hand_joints, effector.open_posture, strict=True))
    return RobotModel(
        spec=get_embodiment("xarm7"),
        worldbody=camera_mount_xml(CAMERA_POS, CAMERA_TARGET) + arm,
        actuators=actuators,
        end_effectors=(effector,),
        home=home,
        extra=mjcf.contact([("link_base", "link1")]),
    )
