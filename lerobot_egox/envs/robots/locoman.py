"""LocoMan: a Go1-like quadruped standing on the table top, with a 3-DoF manipulator and a parallel-jaw gripper on
its front-right foot; the front-right leg is lifted and works as the arm (LocoMan's single-arm manipulation mode).

Go1 dimensions (shared notes): hips at (+-0.1881, +-0.04675) on the trunk, abduction about x; the thigh joint
0.08 m further out, thigh and calf 0.213 m each, pitching about y; foot spheres of radius 0.023. The manipulator
sits on the front-right foot: pitch (y) at (0.0177, -0.033, 0.031) from the foot, roll (x) 0.0531 m further along
the calf, yaw (z) 0.086 m further, then the gripper (EE frame: z along the fingers, x the closing direction).

The trunk is a kinematic body: slide x, y, z and a yaw hinge from the world, each a stiff position servo (the
body-pose action moves it). A small quadruped cannot reach a 0.75 m table from the floor, so it stands on the
table top behind the work area. The three standing legs hold their posture; their contacts with the world (table
and floor) are excluded so that the kinematic trunk does not fight its own feet while it walks (the feet glide).
The main camera is on the trunk front, pitched down at the work area.
"""

from __future__ import annotations

import math
from functools import partial

from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import TABLE_HEIGHT, EndEffector, RobotModel, camera_mount_xml, coupling_xml
from lerobot_egox.envs.robots import parallel_gripper
from lerobot_egox.envs.robots.parallel_gripper import GripperSize

LEGS = ("FR", "FL", "RR", "RL")
HIP = (0.1881, 0.04675)  # hip joint on the trunk, (x, |y|)
THIGH_OFFSET = 0.08  # thigh joint outward of the hip joint
SEGMENT = 0.213  # thigh and calf length
FOOT_RADIUS = 0.023
TRUNK_HALF = (0.1881, 0.0467, 0.057)
LEG_RANGES = {"hip": (-0.863, 0.863), "thigh": (-0.686, 4.501), "calf": (-2.818, -0.888)}
LEG_AXES = {"hip": "1 0 0", "thigh": "0 1 0", "calf": "0 1 0"}
MANIP_RANGES = {"manip_pitch": (-1.6, 4.2), "manip_roll": (-2.6, 2.6), "manip_yaw": (-3.1, 3.1)}
MANIP_AXES = {"manip_pitch": "0 1 0", "manip_roll": "1 0 0", "manip_yaw": "0 0 1"}
MANIP_MOUNT = (0.0177, -0.033, 0.031)  # manipulator pitch joint from the front-right foot
MANIP_LINKS = (0.0531, 0.086)  # pitch -> roll -> yaw, along the calf
STAND = {"hip": 0.0, "thigh": 0.5, "calf": -1.0}  # a tall standing posture: the foot right below the hip
TRUNK_HEIGHT = 2 * SEGMENT * math.cos(STAND["thigh"]) + FOOT_RADIUS  # trunk centre above the table, feet on it
TRUNK_POS = (-0.05, 0.1, TABLE_HEIGHT + TRUNK_HEIGHT)  # trunk centre at home (world)
TRUNK_JOINTS = ("trunk_x", "trunk_y", "trunk_z", "trunk_yaw")
CAMERA_POS = (0.2785, 0.0125, 0.0167)  # the Go1 front camera on the trunk ...
CAMERA_TARGET = (0.56, 0.0125, -0.4)  # ... pitched down (55 degrees) at the work area
# Front-right leg lifted as the arm: gripper 0.16 m ahead of the thigh joint, 0.15 m above the table, facing down.
ARM_HOME = {
    "FR_hip": 0.33,
    "FR_thigh": -0.29,
    "FR_calf": -2.18,
    "manip_pitch": 2.46,
    "manip_roll": -0.33,
    "manip_yaw": 0.0,
}
GRIPPER = GripperSize(
    finger_length=0.045,
    finger_half_thickness=0.005,
    finger_half_width=0.012,
    max_opening=0.034,
    palm_half=(0.045, 0.02, 0.012),
    force=100.0,
)
PREFIX = "right_"
GRIPPER_KP = 6000.0  # stiff enough that a closed grip squeezes with the force limit on anything over 1 cm
LEG_RGBA = "0.2 0.2 0.22 1"
BODY_RGBA = "0.75 0.75 0.78 1"


def leg_joints(leg: str) -> tuple[str, str, str]:
    return f"{leg}_hip", f"{leg}_thigh", f"{leg}_calf"


_joint = partial(mjcf.joint, armature=0.02, damping=1)


def manipulator_xml() -> str:
    """The 3-DoF manipulator and gripper, placed inside the front-right calf (frame at the knee)."""
    mx, my, mz = MANIP_MOUNT
    roll, yaw = MANIP_LINKS
    j = {name: _joint(name, MANIP_AXES[name], MANIP_RANGES[name]) for name in MANIP_RANGES}
    link = f'type="capsule" size="0.016" rgba="{BODY_RGBA}" mass="0.08"'
    gripper_z = yaw + GRIPPER.palm_half[2] * 2
    return (
        f'<body name="manip_pitch_link" pos="{mx} {my} {mz - SEGMENT}" gravcomp="1">{j["manip_pitch"]}'
        f'<geom name="manip_l1" fromto="0 0 0 0 0 {-roll}" {link}/>'
        f'<body name="manip_roll_link" pos="0 0 {-roll}" gravcomp="1">{j["manip_roll"]}'
        f'<geom name="manip_l2" fromto="0 0 0 0 0 {-yaw + 0.02}" {link}/>'
        f'<body name="manip_yaw_link" pos="0 0 {-yaw}" gravcomp="1">{j["manip_yaw"]}'
        f'<geom name="manip_l3" type="cylinder" size="0.02 0.01" rgba="{LEG_RGBA}" mass="0.05"/>'
        f'<body name="{PREFIX}gripper_base" pos="0 0 {-gripper_z + yaw}" quat="0 1 0 0" gravcomp="1">'
        f"{parallel_gripper.gripper_xml(PREFIX, GRIPPER)}</body></body></body></body>"
    )


def leg_xml(leg: str) -> str:
    """One leg (hip, thigh, calf, foot); the front-right one carries the manipulator."""
    front, right = leg[0] == "F", leg[1] == "R"
    sx, sy = (1 if front else -1), (-1 if right else 1)
    hip, thigh, calf = leg_joints(leg)
    limb = f'type="capsule" size="0.02" rgba="{LEG_RGBA}" mass="0.6"'
    foot = f'<geom name="{leg}_foot" type="sphere" pos="0 0 {-SEGMENT}" size="{FOOT_RADIUS}" rgba="0.1 0.1 0.1 1"/>'
    tool = manipulator_xml() if leg == "FR" else ""
    return (
        f'<body name="{leg}_hip" pos="{sx * HIP[0]} {sy * HIP[1]} 0" gravcomp="1">'
        f"{_joint(hip, LEG_AXES['hip'], LEG_RANGES['hip'])}"
        f'<geom name="{leg}_hip" type="cylinder" size="0.045 0.02" quat="0.7071 0.7071 0 0" rgba="{BODY_RGBA}" '
        'mass="0.6"/>'
        f'<body name="{leg}_thigh" pos="0 {sy * THIGH_OFFSET} 0" gravcomp="1">'
        f"{_joint(thigh, LEG_AXES['thigh'], LEG_RANGES['thigh'])}"
        f'<geom name="{leg}_thigh" fromto="0 0 0 0 0 {-SEGMENT}" {limb}/>'
        f'<body name="{leg}_calf" pos="0 0 {-SEGMENT}" gravcomp="1">'
        f"{_joint(calf, LEG_AXES['calf'], LEG_RANGES['calf'])}"
        f'<geom name="{leg}_calf" fromto="0 0 0 0 0 {-SEGMENT + FOOT_RADIUS}" type="capsule" size="0.013" '
        f'rgba="{LEG_RGBA}" mass="0.2"/>{foot}{tool}</body></body></body>'
    )


def trunk_xml() -> str:
    """The kinematic trunk (slides x, y, z and a yaw hinge from the world), its legs and the main camera."""
    x, y, z = TRUNK_POS
    hx, hy, hz = TRUNK_HALF
    slide = 'type="slide" armature="1" damping="50"'
    return (
        f'<body name="trunk" pos="{x} {y} {z}" gravcomp="1">'
        f'<joint name="trunk_x" axis="1 0 0" range="-1 1" {slide}/>'
        f'<joint name="trunk_y" axis="0 1 0" range="-1 1" {slide}/>'
        f'<joint name="trunk_z" axis="0 0 1" range="-0.15 0.1" {slide}/>'
        '<joint name="trunk_yaw" axis="0 0 1" range="-1.6 1.6" armature="1" damping="20"/>'
        f'<geom name="trunk" type="box" size="{hx} {hy} {hz}" rgba="{BODY_RGBA}" mass="5"/>'
        f"{camera_mount_xml(CAMERA_POS, CAMERA_TARGET, fovy=80)}"
        f"{''.join(leg_xml(leg) for leg in LEGS)}</body>"
    )


def build() -> RobotModel:
    """The LocoMan model: kinematic trunk, four legs, the front-right leg's manipulator and gripper."""
    standing = [j for leg in LEGS[1:] for j in leg_joints(leg)]
    arm = (*leg_joints("FR"), *MANIP_RANGES)
    lead, _ = parallel_gripper.joint_names(PREFIX)
    opened, closed = parallel_gripper.postures(GRIPPER)
    effector = EndEffector(
        side="right",
        arm_joints=arm,
        ee_site=f"{PREFIX}gripper_site",
        keypoint_sites=parallel_gripper.keypoint_sites(PREFIX),
        ee_joints=(lead,),
        open_posture=opened,
        closed_posture=closed,
        coupled=parallel_gripper.coupling(PREFIX),
        grasp_depth=GRIPPER.pad_depth,
    )
    ranges = {f"{leg}_{part}": r for leg in LEGS for part, r in LEG_RANGES.items()} | MANIP_RANGES
    servos = [mjcf.position_servo(j, 20000, (-1, 1)) for j in TRUNK_JOINTS[:3]]
    servos.append(mjcf.position_servo("trunk_yaw", 20000, (-1.6, 1.6)))
    servos += [mjcf.position_servo(j, 2000, limits) for j, limits in ranges.items()]
    servos.append(parallel_gripper.actuator_xml(PREFIX, GRIPPER, kp=GRIPPER_KP))
    home = {j: STAND[j.split("_")[1]] for j in standing} | ARM_HOME | {lead: opened[0]}
    excludes = mjcf.excludes((body, "world") for leg in LEGS[1:] for body in (f"{leg}_thigh", f"{leg}_calf"))
    excludes += mjcf.excludes(("trunk", f"{leg}_hip") for leg in LEGS)
    excludes += parallel_gripper.contact_exclude_xml(PREFIX)
    return RobotModel(
        spec=get_embodiment("locoman"),
        worldbody=trunk_xml(),
        actuators="".join(servos),
        end_effectors=(effector,),
        home=home,
        extra=f"<contact>{excludes}</contact>{coupling_xml((effector,))}",
        body_joints=(*TRUNK_JOINTS, *standing),
        held_joints=tuple(standing),
        body_frame="trunk",
        table_near_edge=-0.45,
    )
