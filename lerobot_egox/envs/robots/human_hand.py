"""A human hand built from capsules: a palm, four fingers and an opposable thumb, carried by a free-floating wrist.

Hand frame (the EE frame, at the centre of the palm's face): x from the wrist toward the fingers (the closing
direction: the thumb closes toward the fingers under the palm), z out of the palm, y = z x x. The thumb sits at
the palm's proximal corner on the radial side (-y for a right hand, +y for a left one), spread sideways when
open; its carpometacarpal joints swing it toward the fingers (``thumb_cmc_swing``) and under the palm
(``thumb_cmc_flex``), ``thumb_mcp`` / ``thumb_ip`` flex it. Each finger has an abduction and a flexion joint at
its knuckle (``<finger>_abd``, ``<finger>_mcp``), a flexion joint at the middle joint (``<finger>_pip``), and a
passive distal joint that follows it as in a human finger (``<finger>_dip`` = 0.7 ``<finger>_pip``).

The wrist is a 6-DoF chain from the world (slides x, y, z, then hinges about z, y, x: yaw, pitch, roll of the
hand) at the wrist, 5.5 cm behind and 1.5 cm above the palm centre of a palm-down hand. Sizes are an adult's:
palm 9 x 8 cm, fingers 7-9 cm, thumb 10 cm from the carpometacarpal joint.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import Coupling, EndEffector

FINGERS = ("index", "middle", "ring", "little")
# Knuckle (x along the palm, y across it from the thumb side) and segment lengths (proximal, middle, distal).
KNUCKLE = {"index": (0.045, 0.027), "middle": (0.047, 0.009), "ring": (0.045, -0.009), "little": (0.040, -0.027)}
SEGMENTS = {
    "index": (0.040, 0.023, 0.018),
    "middle": (0.045, 0.027, 0.019),
    "ring": (0.042, 0.026, 0.019),
    "little": (0.034, 0.019, 0.017),
    "thumb": (0.045, 0.032, 0.026),
}
THUMB_BASE = (-0.032, 0.03, -0.01)  # carpometacarpal joint (y toward the thumb side)
THUMB_TILT = 0.35  # the thumb at rest: out of the palm (z), tilted this much (y / z) toward its side
FINGER_RADIUS = 0.0085
THUMB_RADIUS = 0.0095
PALM_HALF = (0.045, 0.04, 0.012)
WRIST = (-0.055, 0.0, -0.015)  # the wrist joint centre in the hand frame
DIP_RATIO = 0.7
FINGER_RANGES = {"abd": (-0.35, 0.35), "mcp": (-0.3, 1.75), "pip": (0.0, 1.9), "dip": (0.0, 1.4)}
THUMB_RANGES = {"cmc_abd": (-0.7, 0.7), "cmc_flex": (-1.2, 1.2), "mcp": (-0.2, 1.2), "ip": (-0.3, 1.4)}
FINGER_JOINTS = ("abd", "mcp", "pip")
THUMB_JOINTS = ("cmc_abd", "cmc_flex", "mcp", "ip")
# Postures per digit, fingers (abd, mcp, pip), thumb (cmc_abd, cmc_flex, mcp, ip), fitted to fingertip
# positions in the hand frame. Open (a pre-shape around an object below the palm): finger tips 6.5 cm ahead of
# the palm centre and 5.5 cm below it, the thumb tip 4.5 cm behind it and 6.5 cm below. Closed (a top-down
# pinch), 6.5 cm below the palm: finger and thumb tips meet below the palm centre, so that a closed hand
# squeezes any object up to 5 cm wide between pads (force-limited servos bound the squeeze). The thumb's open and
# closed postures differ mainly in its carpometacarpal flexion, so that blends of their fingertip positions
# retarget along a smooth path.
OPEN = {
    "index": (0.0, 0.58, 0.93),
    "middle": (0.0, 0.5, 1.12),
    "ring": (0.0, 0.5, 1.04),
    "little": (0.0, 0.63, 0.8),
    "thumb": (-0.4, -0.98, 0.84, 1.1),
}
CLOSED = {
    "index": (0.0, 1.72, 0.42),
    "middle": (0.0, 1.61, 0.61),
    "ring": (0.0, 1.59, 0.6),
    "little": (0.0, 1.72, 0.36),
    "thumb": (-0.62, -0.45, 0.84, 0.95),
}
# Wrist chain joints: (suffix, type, axis, range, servo stiffness) from the world to the hand.
WRIST_CHAIN = (
    ("x", "slide", "1 0 0", (-0.6, 0.6), 3000.0),
    ("y", "slide", "0 1 0", (-0.6, 0.6), 3000.0),
    ("z", "slide", "0 0 1", (-0.3, 0.5), 3000.0),
    ("rz", "hinge", "0 0 1", (-4.0, 4.0), 300.0),
    ("ry", "hinge", "0 1 0", (-1.5, 1.5), 300.0),
    ("rx", "hinge", "1 0 0", (-2.5, 2.5), 300.0),
)
# Hand geoms touch objects and the table, never the other hand or themselves (contype 2 & conaffinity 1 = 0).
CONTACT = 'contype="2" conaffinity="1" condim="4" friction="1.5 0.02 0.002" solref="0.01 1" priority="1"'
SKIN = "0.87 0.68 0.55 1"


_joint = partial(mjcf.joint, armature=0.002, damping=0.05)  # finger joints: light, lightly damped


def _chain(prefix: str, digit: str, joints: tuple[str, str, str], radius: float) -> str:
    """Three capsule segments along x; ``joints`` are the MJCF joints of the proximal, middle and distal body."""
    l1, l2, l3 = SEGMENTS[digit]
    cap = f'type="capsule" size="{radius}" rgba="{SKIN}" mass="0.015" {CONTACT}'
    return (
        f'{joints[0]}<geom name="{prefix}{digit}_prox" fromto="0 0 0 {l1} 0 0" {cap}/>'
        f'<body name="{prefix}{digit}_mid" pos="{l1} 0 0" gravcomp="1">{joints[1]}'
        f'<geom name="{prefix}{digit}_midg" fromto="0 0 0 {l2} 0 0" {cap}/>'
        f'<body name="{prefix}{digit}_dist" pos="{l2} 0 0" gravcomp="1">{joints[2]}'
        f'<geom name="{prefix}{digit}_distg" fromto="0 0 0 {l3} 0 0" {cap}/>'
        f'<site name="{prefix}{digit}_tip" pos="{l3 + radius} 0 0" size="0.004" rgba="1 0.8 0 1"/>'
        "</body></body>"
    )


def thumb_sign(side: str) -> int:
    """+1 when the thumb is on the hand frame's +y side (a left hand), -1 for a right hand."""
    return 1 if side == "left" else -1


def hand_xml(side: str) -> str:
    """The palm, fingers and thumb of one hand, to be placed in a body whose frame is the hand frame."""
    prefix, sign = f"{side}_", thumb_sign(side)
    px, py, pz = PALM_HALF
    flex = "0 -1 0"  # positive flexion curls a digit toward the palm normal (+z)
    parts = [
        f'<geom name="{prefix}palm" type="box" pos="0 0 {-pz}" size="{px} {py} {pz}" rgba="{SKIN}" mass="0.3" '
        f"{CONTACT}/>",
        f'<site name="{prefix}palm_site" size="0.006" rgba="0 1 1 1"/>',
    ]
    for finger in FINGERS:
        x, y = KNUCKLE[finger]
        name = f"{prefix}{finger}"
        joints = (
            _joint(f"{name}_abd", "0 0 1", FINGER_RANGES["abd"]) + _joint(f"{name}_mcp", flex, FINGER_RANGES["mcp"]),
            _joint(f"{name}_pip", flex, FINGER_RANGES["pip"]),
            _joint(f"{name}_dip", flex, FINGER_RANGES["dip"]),
        )
        parts.append(
            f'<body name="{name}_base" pos="{x} {sign * y} {-pz}" gravcomp="1">'
            f"{_chain(prefix, finger, joints, FINGER_RADIUS)}</body>"
        )
    # At rest the thumb hangs out of the palm (palmar abduction), tilted to its side; flexion swings it toward
    # the fingers, abduction away from the palm's midline.
    tx, ty, tz = THUMB_BASE
    d = np.array([0.0, sign * THUMB_TILT, 1.0]) / np.hypot(THUMB_TILT, 1.0)
    y = np.cross([1.0, 0.0, 0.0], d)
    joints = (
        _joint(f"{prefix}thumb_cmc_abd", f"0 0 {-sign}", THUMB_RANGES["cmc_abd"])
        + _joint(f"{prefix}thumb_cmc_flex", flex, THUMB_RANGES["cmc_flex"]),
        _joint(f"{prefix}thumb_mcp", flex, THUMB_RANGES["mcp"]),
        _joint(f"{prefix}thumb_ip", flex, THUMB_RANGES["ip"]),
    )
    axes = " ".join(f"{v:.6f}" for v in (*d, *y))
    parts.append(
        f'<body name="{prefix}thumb_base" pos="{tx} {sign * ty} {tz}" xyaxes="{axes}" gravcomp="1">'
        f"{_chain(prefix, 'thumb', joints, THUMB_RADIUS)}</body>"
    )
    return "".join(parts)


def wrist_joints(side: str) -> tuple[str, ...]:
    """The 6 wrist joints of one hand: slides x, y, z then hinges about z, y, x."""
    return tuple(f"{side}_wrist_{suffix}" for suffix, *_ in WRIST_CHAIN)


def wrist_xml(side: str, pos: tuple[float, float, float]) -> str:
    """A palm-down hand, fingers along world +x, its palm centre at world ``pos``, on its 6-DoF wrist chain."""
    joints = "".join(
        mjcf.joint(f"{side}_wrist_{suffix}", axis, (lo, hi), armature=0.02, kind=kind)
        for suffix, kind, axis, (lo, hi), _ in WRIST_CHAIN
    )
    wx, wy, wz = WRIST
    # Palm down: the hand frame is turned half a turn about x, so its y and z are world -y and -z.
    x, y, z = pos[0] + wx, pos[1] - wy, pos[2] - wz
    return (
        f'<body name="{side}_wrist" pos="{x} {y} {z}" gravcomp="1">{joints}'
        '<inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>'
        f'<body name="{side}_hand" pos="{-wx} {wy} {wz}" quat="0 1 0 0" gravcomp="1">{hand_xml(side)}</body></body>'
    )


def ee_joints(side: str) -> tuple[str, ...]:
    """The actuated hand joints of one side: (abd, mcp, pip) per finger, then the thumb's four."""
    names = [f"{side}_{finger}_{j}" for finger in FINGERS for j in FINGER_JOINTS]
    return tuple(names + [f"{side}_thumb_{j}" for j in THUMB_JOINTS])


def posture(closed: bool) -> tuple[float, ...]:
    """Open or closed (grasp) hand joint angles in :func:`ee_joints` order (the same for both sides)."""
    table = CLOSED if closed else OPEN
    return tuple(angle for digit in (*FINGERS, "thumb") for angle in table[digit])


def effector(side: str) -> EndEffector:
    """One hand as an end effector: the wrist chain is its arm, the fingertips its keypoints."""
    return EndEffector(
        side=side,
        arm_joints=wrist_joints(side),
        ee_site=f"{side}_palm_site",
        keypoint_sites=tuple(f"{side}_{digit}_tip" for digit in ("thumb", *FINGERS)),
        ee_joints=ee_joints(side),
        open_posture=posture(closed=False),
        closed_posture=posture(closed=True),
        coupled=tuple(Coupling(f"{side}_{f}_dip", f"{side}_{f}_pip", DIP_RATIO, 0.0) for f in FINGERS),
        grasp_depth=0.065,
    )


def actuators_xml(side: str, kp: float = 60.0, force: float = 15.0) -> str:
    """Position servos: stiff ones on the wrist chain, force-limited ones on the hand joints."""
    wrist = "".join(
        mjcf.position_servo(f"{side}_wrist_{suffix}", stiffness, limits)
        for suffix, _, _, limits, stiffness in WRIST_CHAIN
    )
    hand = "".join(mjcf.position_servo(j, kp, (-1, 2), (-force, force)) for j in ee_joints(side))
    return wrist + hand
