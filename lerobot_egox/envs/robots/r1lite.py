"""Galaxea R1 Lite: a planar mobile base on the floor, a 3-joint pitch torso, two 6-DoF arms with parallel grippers.

Kinematics of the public R1 Lite model: torso pitch joints ``torso_1`` at (0.092, 0, 0.149) above the base link
(0.182 above the floor), ``torso_2`` and ``torso_3`` each 0.35 above the previous one; arms based on the top torso
link at (0, +-0.335, 0.123) with axes z, y, y, y, z, x, offsets (0, 0.031, 0.049), (-0.30, 0, 0), (0.175, 0, 0.075),
(0.08, -0.031, 0.04), (0.022, 0, -0.04) (y mirrored on the right) and the gripper 0.082 ahead of the last joint;
the head camera on the top torso link at (0.055, 0, 0.632). The arm bases are mounted upright (joint 1 axis up, as
the shared notes give no mount rotation), so the elbows work above the shoulders. The gripper
(:mod:`~lerobot_egox.envs.robots.parallel_gripper`, 0.05 per finger) points along the last link's x and closes
along its z, and its servo is stiffer than the module's default (kp 4000, 60 N): a kp of 800 squeezes a 2.6 cm
scoop handle with only about 10 N, and the scoop then pivots in the grasp.

Simplifications: the swerve base is a kinematic planar base (slide x, slide y, hinge yaw from the world, position
servos; its geoms and the torso's do not collide with anything, the wheels do not touch the floor); the torso
joints are held at a forward-leaning work posture (the IK keeps them there), so that the top torso link, which
carries the camera, moves only with the base: it is the body frame the body-pose action drives.
"""

from __future__ import annotations

from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import EndEffector, RobotModel, coupling_xml
from lerobot_egox.envs.robots import parallel_gripper as pg

ARM_RANGES = (
    (-2.862, 2.862),
    (0.017, 3.124),
    (-3.299, -0.017),
    (-1.553, 1.553),
    (-1.553, 1.553),
    (-2.862, 2.862),
)
ARM_AXES = ("0 0 1", "0 1 0", "0 1 0", "0 1 0", "0 0 1", "1 0 0")
TORSO_RANGES = {"torso_1": (-1.553, 0.419), "torso_2": (-2.688, 2.688), "torso_3": (-1.553, 1.553)}
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
# Work posture of the torso: leaning forward (shoulders ahead of the base), the top link level.
TORSO_HOME = {"torso_1": 0.25, "torso_2": 0.45, "torso_3": -0.70}
# Ready posture of each arm: gripper pointing down in front of the shoulder, above the table (left side; the right
# arm mirrors joints 1, 5 and 6).
ARM_HOME = (-0.58, 2.34, -0.37, -0.4, 0.0, -0.58)
HEAD_PITCH_XYAXES = "0.866 0 0.5"  # camera y axis up and forward: the camera looks 60 deg down
START = (-0.42, 0.0)  # world (x, y) of the base at reset: set back from the table, which it then drives up to
TABLE_NEAR_EDGE = 0.18
SIDES = {"left": 1.0, "right": -1.0}
GRIPPER = pg.GripperSize(max_opening=0.05, force=60.0)
GRIPPER_KP = 4000
LINK = 'rgba="0.85 0.85 0.88 1"'
DARK = 'rgba="0.2 0.2 0.22 1"'
NO_COLLISION = 'contype="2" conaffinity="2"'  # base and torso geoms: no contact with the floor, table or objects


def arm_joints(side: str) -> tuple[str, ...]:
    return tuple(f"{side}_arm_{i}" for i in range(1, 7))


def _arm_xml(side: str) -> str:
    s = SIDES[side]
    names = arm_joints(side)
    joints = [
        mjcf.joint(n, a, limits, armature=0.05, damping=1)
        for n, a, limits in zip(names, ARM_AXES, ARM_RANGES, strict=True)
    ]

    def link(fromto: str, radius: float) -> str:
        return f'<geom type="capsule" fromto="{fromto}" size="{radius}" {LINK} mass="0.4"/>'

    grip_quat = "0 0.707107 0 0.707107"  # gripper z (approach) along the last link's x, x (closing) along its z
    return (
        f'<body name="{side}_arm_base" pos="0 {0.335 * s} 0.123" gravcomp="1">'
        f'<geom type="cylinder" size="0.04 0.03" {DARK} {NO_COLLISION} mass="0.3"/>'
        f'<body name="{side}_arm_link1" gravcomp="1">{joints[0]}{link(f"0 0 0 0 {0.031 * s} 0.049", 0.035)}'
        f'<body name="{side}_arm_link2" pos="0 {0.031 * s} 0.049" gravcomp="1">{joints[1]}'
        f"{link('0 0 0 -0.30 0 0', 0.035)}"
        f'<body name="{side}_arm_link3" pos="-0.30 0 0" gravcomp="1">{joints[2]}{link("0 0 0 0.175 0 0.075", 0.03)}'
        f'<body name="{side}_arm_link4" pos="0.175 0 0.075" gravcomp="1">{joints[3]}'
        f"{link(f'0 0 0 0.08 {-0.031 * s} 0.04', 0.028)}"
        f'<body name="{side}_arm_link5" pos="0.08 {-0.031 * s} 0.04" gravcomp="1">{joints[4]}'
        f"{link('0 0 0 0.022 0 -0.04', 0.026)}"
        f'<body name="{side}_arm_link6" pos="0.022 0 -0.04" gravcomp="1">{joints[5]}'
        f'<geom type="cylinder" size="0.03 0.02" pos="0.04 0 0" quat="0.707107 0 0.707107 0" {DARK} mass="0.1"/>'
        f'<body name="{side}_gripper_link" pos="0.082 0 0" quat="{grip_quat}" gravcomp="1">'
        f"{pg.gripper_xml(f'{side}_', GRIPPER)}</body>"
        "</body></body></body></body></body></body></body>"
    )


def _torso_joint(name: str) -> str:
    return mjcf.joint(name, "0 1 0", TORSO_RANGES[name], armature=0.1, damping=5)


def worldbody_xml() -> str:
    """The base, torso, head camera and both arms."""
    wheels = "".join(
        f'<geom type="cylinder" size="0.06 0.025" pos="{x} {y} 0.06" quat="0.707107 0.707107 0 0" {DARK} '
        f"{NO_COLLISION}/>"
        for x, y in ((0.292, -0.001), (-0.168, 0.239), (-0.168, -0.241))
    )
    torso = f'type="capsule" fromto="0 0 0 0 0 0.35" size="0.06" {LINK} {NO_COLLISION} mass="2"'
    return (
        f'<body name="base" pos="{START[0]} {START[1]} 0" gravcomp="1">'
        '<joint name="base_x" type="slide" axis="1 0 0" armature="5" damping="50"/>'
        '<joint name="base_y" type="slide" axis="0 1 0" armature="5" damping="50"/>'
        '<joint name="base_yaw" axis="0 0 1" armature="2" damping="20"/>'
        f'<geom type="box" size="0.24 0.2 0.06" pos="0.06 0 0.18" {DARK} {NO_COLLISION} mass="20"/>{wheels}'
        f'<body name="torso_link1" pos="0.092 0 0.331" gravcomp="1">{_torso_joint("torso_1")}<geom {torso}/>'
        f'<body name="torso_link2" pos="0 0 0.35" gravcomp="1">{_torso_joint("torso_2")}<geom {torso}/>'
        f'<body name="torso_link3" pos="0 0 0.35" gravcomp="1">{_torso_joint("torso_3")}'
        f'<geom type="box" size="0.045 0.3 0.05" pos="-0.02 0 0.1" {LINK} {NO_COLLISION} mass="3"/>'
        f'<geom type="capsule" fromto="0 0 0.15 0 0 0.58" size="0.03" {DARK} {NO_COLLISION} mass="0.5"/>'
        f'<geom type="box" size="0.04 0.08 0.04" pos="0.02 0 0.632" {DARK} {NO_COLLISION} mass="0.3"/>'
        f'<camera name="main" pos="0.055 0 0.632" xyaxes="0 -1 0 {HEAD_PITCH_XYAXES}" fovy="75"/>'
        f"{_arm_xml('left')}{_arm_xml('right')}"
        "</body></body></body></body>"
    )


def build() -> RobotModel:
    """The R1 Lite model: base, torso, camera, arms, grippers."""
    effectors = []
    home = {j: 0.0 for j in BASE_JOINTS} | dict(TORSO_HOME)
    actuators = [mjcf.position_servo(j, 40000, (-3.0, 3.0)) for j in BASE_JOINTS]
    actuators += [mjcf.position_servo(j, 20000, TORSO_RANGES[j]) for j in TORSO_RANGES]
    opened, closed = pg.postures(GRIPPER)
    for side, s in SIDES.items():
        names = arm_joints(side)
        actuators += [mjcf.position_servo(j, 3000, limits) for j, limits in zip(names, ARM_RANGES, strict=True)]
        actuators.append(pg.actuator_xml(f"{side}_", GRIPPER, kp=GRIPPER_KP))
        mirror = (s, 1, 1, 1, s, s)
        home |= {j: q * m for j, q, m in zip(names, ARM_HOME, mirror, strict=True)}
        home[pg.joint_names(f"{side}_")[0]] = GRIPPER.max_opening
        effectors.append(
            EndEffector(
                side=side,
                arm_joints=names,
                ee_site=f"{side}_gripper_site",
                keypoint_sites=pg.keypoint_sites(f"{side}_"),
                ee_joints=(pg.joint_names(f"{side}_")[0],),
                open_posture=opened,
                closed_posture=closed,
                coupled=pg.coupling(f"{side}_"),
                grasp_depth=GRIPPER.pad_depth,
            )
        )
    effectors_t = tuple(effectors)
    excludes = "".join(pg.contact_exclude_xml(f"{side}_") for side in SIDES)
    return RobotModel(
        spec=get_embodiment("r1lite"),
        worldbody=worldbody_xml(),
        actuators="".join(actuators),
        end_effectors=effectors_t,
        home=home,
        extra=f"<contact>{excludes}</contact>{coupling_xml(effectors_t)}",
        body_joints=(*BASE_JOINTS, *TORSO_RANGES),
        held_joints=tuple(TORSO_RANGES),
        body_frame="torso_link3",
        table_near_edge=TABLE_NEAR_EDGE,
    )
