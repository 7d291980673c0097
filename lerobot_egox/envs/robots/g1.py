"""Unitree G1 upper body standing behind the table, with Inspire-like hands; the head camera is the main camera.

The pelvis is welded at the real standing height (0.793 m) behind the table's near edge, the legs are static
geoms. Waist yaw (z) at the pelvis, waist roll (x) and pitch (y) at (-0.004, 0, 0.044); the torso carries the
head camera and two 7-DoF arms (shoulder pitch y, roll x, yaw z, elbow y, wrist roll x, pitch y, yaw z) with the
offsets and ranges of the public G1 model. The waist joints are held at a forward lean (the IK keeps them there),
so the head camera, and F_u with it, stays still while the arms work. The hands are
:mod:`~lerobot_egox.envs.robots.inspire_hand`.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import RobotModel, coupling_xml
from lerobot_egox.envs.robots import inspire_hand
from lerobot_egox.geometry import quat_from_matrix

SIDES = ("left", "right")
ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
AXES = dict(zip(ARM, ("0 1 0", "1 0 0", "0 0 1", "0 1 0", "1 0 0", "0 1 0", "0 0 1"), strict=True))
# Left-arm ranges; the right arm mirrors the roll and yaw joints.
RANGES = {
    "shoulder_pitch": (-3.089, 2.670),
    "shoulder_roll": (-1.588, 2.252),
    "shoulder_yaw": (-2.618, 2.618),
    "elbow": (-1.047, 2.094),
    "wrist_roll": (-1.972, 1.972),
    "wrist_pitch": (-1.614, 1.614),
    "wrist_yaw": (-1.614, 1.614),
}
MIRRORED = ("shoulder_roll", "shoulder_yaw", "wrist_roll", "wrist_yaw")
# Child-body offsets of the left arm (y mirrored for the right): each joint's body in its parent's frame.
OFFSETS = {
    "shoulder_pitch": (0.004, 0.100, 0.248),  # in the torso frame
    "shoulder_roll": (0.0, 0.038, -0.0138),
    "shoulder_yaw": (0.0, 0.006, -0.1032),
    "elbow": (0.0158, 0.0, -0.0805),
    "wrist_roll": (0.1, 0.0019, -0.01),
    "wrist_pitch": (0.038, 0.0, 0.0),
    "wrist_yaw": (0.046, 0.0, 0.0),
}
PALM_X = 0.08  # palm centre ahead of the wrist yaw joint
WAIST = {
    "waist_yaw": ("0 0 1", (-2.618, 2.618)),
    "waist_roll": ("1 0 0", (-0.52, 0.52)),
    "waist_pitch": ("0 1 0", (-0.52, 0.52)),
}
PELVIS_POS = (0.07, 0.0, 0.793)  # behind the table's near edge, at the real standing height
TABLE_NEAR_EDGE = 0.15
LEAN = 0.5  # waist pitch (forward lean) held while working: the short arms then reach the far containers
CAMERA_POS = (0.0576, 0.0175, 0.42)  # head camera (D435) on the torso ...
CAMERA_PITCH = 0.83  # ... pitched down
# Ready posture of the left arm (mirrored for the right): palm down 0.23 m above the table at (0.33, 0.3), beside
# the blocks and in front of the containers, elbow out.
HOME_ARM = {
    "shoulder_pitch": 0.077,
    "shoulder_roll": 0.419,
    "shoulder_yaw": 0.969,
    "elbow": -0.76,
    "wrist_roll": 0.673,
    "wrist_pitch": -0.097,
    "wrist_yaw": -0.534,
}
GRASP_DEPTH = 0.05  # palm face above a grasped cube's centre in a top-down grasp
WHITE = 'rgba="0.85 0.85 0.87 1"'
DARK = 'rgba="0.2 0.2 0.22 1"'
MOTOR = '<inertial pos="0 0 0" mass="0.3" diaginertia="2e-4 2e-4 2e-4"/>'  # a link without geoms: its motor


def _side_sign(side: str) -> float:
    return 1.0 if side == "left" else -1.0


def arm_joint_names(side: str) -> tuple[str, ...]:
    return tuple(f"{side}_{j}" for j in ARM)


def _range(side: str, joint: str) -> tuple[float, float]:
    lo, hi = RANGES[joint]
    return (-hi, -lo) if side == "right" and joint in MIRRORED else (lo, hi)


_joint = partial(mjcf.joint, armature=0.02, damping=0.5)


def _capsule(name: str, fromto: tuple[float, ...], radius: float, mass: float, rgba: str = WHITE) -> str:
    ends = " ".join(f"{v:g}" for v in fromto)
    return f'<geom name="{name}" type="capsule" fromto="{ends}" size="{radius}" {rgba} mass="{mass}"/>'


def arm_xml(side: str) -> str:
    """One arm from the shoulder pitch body to the hand, placed inside the torso body."""
    s = _side_sign(side)
    geoms = {
        "shoulder_pitch": _capsule(f"{side}_shoulder", (0, 0, 0, 0, s * 0.038, -0.0138), 0.035, 0.5),
        "shoulder_roll": MOTOR,
        "shoulder_yaw": _capsule(f"{side}_upper_arm", (0, 0, 0.08, 0, 0, -0.07), 0.032, 0.6),
        "elbow": _capsule(f"{side}_forearm", (0, 0, 0, 0.1, 0, -0.01), 0.028, 0.5),
        "wrist_roll": MOTOR,
        "wrist_pitch": _capsule(f"{side}_wrist", (0, 0, 0, 0.046, 0, 0), 0.024, 0.2),
        "wrist_yaw": MOTOR,
    }
    # The hand frame: x along the forearm; at zero the palm (z) faces the body's midline.
    pz = inspire_hand.PALM_HALF[2]
    quat = f"0.707107 {s * 0.707107} 0 0"
    hand = (
        f'<body name="{side}_hand" pos="{PALM_X} {-s * pz} 0" quat="{quat}" gravcomp="1">'
        f"{inspire_hand.hand_xml(side)}</body>"
    )
    xml = hand
    for joint in reversed(ARM):
        x, y, z = OFFSETS[joint]
        name = f"{side}_{joint}"
        xml = (
            f'<body name="{name}_link" pos="{x} {s * y} {z}" gravcomp="1">'
            f"{_joint(name, AXES[joint], _range(side, joint))}{geoms[joint]}{xml}</body>"
        )
    return xml


def torso_xml() -> str:
    """The torso (waist pitch body): chest, head with the main camera, both arms."""
    cx, cy, cz = CAMERA_POS
    # MuJoCo cameras look along -z with y up: turn the camera to look along +x, then pitch it down.
    look = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # columns: camera x, y, z in the torso
    c, s = np.cos(CAMERA_PITCH), np.sin(CAMERA_PITCH)
    pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    q = quat_from_matrix(pitch @ look)
    return (
        f'<geom name="chest" type="box" pos="0.0 0 0.2" size="0.07 0.085 0.09" {WHITE} mass="4"/>'
        f'<geom name="abdomen" type="capsule" fromto="0 0 0.03 0 0 0.12" size="0.07" {DARK} mass="2"/>'
        f'<geom name="neck" type="capsule" fromto="0 0 0.29 0 0 0.34" size="0.03" {DARK} mass="0.3" contype="0" '
        'conaffinity="0"/>'
        f'<geom name="head" type="sphere" pos="0.0 0 0.41" size="0.07" {DARK} mass="1" contype="0" conaffinity="0"/>'
        f'<camera name="main" pos="{cx} {cy} {cz}" quat="{q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}" fovy="70"/>'
        + "".join(arm_xml(side) for side in SIDES)
    )


def _self_contact_excludes() -> list[tuple[str, str]]:
    """Body pairs that do not collide: neighbouring links, and the arms with the trunk (the IK has no
    self-collision avoidance; a forearm may pass in front of the chest when a hand works near the midline)."""
    pairs = [("pelvis", "waist_yaw_link"), ("waist_yaw_link", "waist_roll_link"), ("pelvis", "waist_pitch_link")]
    for side in SIDES:
        pairs += [("waist_pitch_link", f"{side}_{link}_link") for link in ("shoulder_pitch", "shoulder_roll")]
        pairs += [
            (trunk, f"{side}_{link}_link")
            for trunk in ("pelvis", "waist_pitch_link")
            for link in ("shoulder_yaw", "elbow", "wrist_pitch")
        ]
        pairs += [
            (f"{side}_shoulder_pitch_link", f"{side}_shoulder_yaw_link"),
            (f"{side}_shoulder_yaw_link", f"{side}_elbow_link"),
            (f"{side}_elbow_link", f"{side}_wrist_pitch_link"),
        ]
    return pairs


def build() -> RobotModel:
    """The G1 upper body with Inspire-like hands, standing at the table."""
    x, y, z = PELVIS_POS
    legs = "".join(
        _capsule(
            f"{side}_leg", (0, _side_sign(side) * 0.07, -0.05, 0, _side_sign(side) * 0.08, 0.08 - z), 0.05, 1, DARK
        )
        for side in SIDES
    )
    waist = torso_xml()
    for joint, pos, inner in (
        ("waist_pitch", "0 0 0", ""),
        ("waist_roll", "-0.004 0 0.044", MOTOR),
        ("waist_yaw", "0 0 0", MOTOR),
    ):
        axis, limits = WAIST[joint]
        waist = f'<body name="{joint}_link" pos="{pos}" gravcomp="1">{_joint(joint, axis, limits)}{inner}{waist}</body>'
    worldbody = (
        f'<body name="pelvis" pos="{x} {y} {z}">'
        f'<geom name="pelvis" type="box" size="0.06 0.11 0.05" {DARK}/>{legs}{waist}</body>'
    )
    effectors = tuple(inspire_hand.effector(side, arm_joint_names(side), GRASP_DEPTH) for side in SIDES)
    actuators = "".join(mjcf.position_servo(j, 3000, WAIST[j][1]) for j in WAIST)
    home: dict[str, float] = {"waist_yaw": 0.0, "waist_roll": 0.0, "waist_pitch": LEAN}
    for side in SIDES:
        for joint in ARM:
            name = f"{side}_{joint}"
            lo, hi = _range(side, joint)
            actuators += mjcf.position_servo(name, 1500, (lo, hi))
            home[name] = HOME_ARM[joint] * (_side_sign(side) if joint in MIRRORED else 1.0)
        actuators += inspire_hand.actuators_xml(side)
        home |= inspire_hand.home(side)
    excludes = mjcf.excludes(_self_contact_excludes())
    excludes += "".join(inspire_hand.contact_exclude_xml(side, f"{side}_wrist_pitch_link") for side in SIDES)
    return RobotModel(
        spec=get_embodiment("g1"),
        worldbody=worldbody,
        actuators=actuators,
        end_effectors=effectors,
        home=home,
        extra=f"<contact>{excludes}</contact>{coupling_xml(effectors)}",
        body_joints=tuple(WAIST),
        held_joints=tuple(WAIST),
        table_near_edge=TABLE_NEAR_EDGE,
    )
