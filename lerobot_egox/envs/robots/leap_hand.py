"""A LEAP-like 16-DoF four-finger hand built from capsules (three fingers and an opposing thumb).

Hand frame: origin at the palm face centre, x along the fingers, z out of the palm (toward a grasped object).
Fingers sit at the palm's distal edge, the thumb at its proximal edge facing them, so closing the hand squeezes an
object between finger pads and thumb pad. The thumb's ``cmc`` swings it sideways, ``axl``/``mcp``/``ipl`` flex it.
Joint names follow the embodiment spec (``index_mcp``, ..., ``thumb_ipl``).
"""

from __future__ import annotations

from functools import partial

from lerobot_egox.envs import mjcf

FINGERS = ("index", "middle", "ring")
FINGER_Y = {"index": 0.04, "middle": 0.0, "ring": -0.04}
SEGMENTS = (0.038, 0.036, 0.03)
RADIUS = 0.009
PALM_HALF = (0.05, 0.06, 0.012)
# (mcp, rot, pip, dip) per finger, (cmc, axl, mcp, ipl) for the thumb, in the spec order.
OPEN = {"mcp": 0.45, "rot": 0.0, "pip": 0.35, "dip": 0.2}
CLOSED = {"mcp": 1.25, "rot": 0.0, "pip": 0.9, "dip": 0.5}
THUMB_OPEN = {"cmc": 0.0, "axl": 0.45, "mcp": 0.35, "ipl": 0.2}
THUMB_CLOSED = {"cmc": 0.0, "axl": 1.25, "mcp": 0.9, "ipl": 0.5}
FINGER_RANGES = {"mcp": (-0.314, 2.23), "rot": (-1.047, 1.047), "pip": (-0.506, 1.885), "dip": (-0.366, 2.042)}
THUMB_RANGES = {"cmc": (-0.349, 2.094), "axl": (-0.349, 2.094), "mcp": (-0.47, 2.443), "ipl": (-1.34, 1.88)}
CONTACT = 'condim="4" friction="1.5 0.02 0.002" solref="0.01 1" priority="1"'


_joint = partial(mjcf.joint, armature=0.002, damping=0.05)  # finger joints: light, lightly damped


def _digit(prefix: str, name: str, pos: str, quat: str, joints: list[tuple[str, str, tuple]], tip: str) -> str:
    """A chain of three capsule segments; ``joints`` are (joint name, axis, range) on the first and later links."""
    first = "".join(_joint(f"{prefix}{j}", a, r) for j, a, r in joints[:2])
    mid, dist = (_joint(f"{prefix}{j}", a, r) for j, a, r in joints[2:])
    l1, l2, l3 = SEGMENTS
    cap = f'type="capsule" size="{RADIUS}" rgba="0.15 0.15 0.17 1" mass="0.02" {CONTACT}'
    return (
        f'<body name="{prefix}{name}_base" pos="{pos}" quat="{quat}" gravcomp="1">{first}'
        f'<geom name="{prefix}{name}_prox" fromto="0 0 0 {l1} 0 0" {cap}/>'
        f'<body name="{prefix}{name}_mid" pos="{l1} 0 0" gravcomp="1">{mid}'
        f'<geom name="{prefix}{name}_midg" fromto="0 0 0 {l2} 0 0" {cap}/>'
        f'<body name="{prefix}{name}_dist" pos="{l2} 0 0" gravcomp="1">{dist}'
        f'<geom name="{prefix}{name}_distg" fromto="0 0 0 {l3} 0 0" {cap}/>'
        f'<site name="{prefix}{tip}" pos="{l3 + RADIUS} 0 0" size="0.004" rgba="1 0.8 0 1"/>'
        "</body></body></body>"
    )


def hand_xml(prefix: str = "") -> str:
    """The hand's bodies, to be placed inside the wrist body; the palm frame is the body's frame."""
    px, py, pz = PALM_HALF
    flex = "0 -1 0"  # positive flexion curls a digit toward the palm normal (+z)
    parts = [
        f'<geom name="{prefix}palm" type="box" pos="0 0 {-pz}" size="{px} {py} {pz}" rgba="0.2 0.2 0.22 1" '
        f'mass="0.3" {CONTACT}/>',
        f'<site name="{prefix}palm_site" size="0.006" rgba="0 1 1 1"/>',
    ]
    for finger in FINGERS:
        joints = [
            (f"{finger}_rot", "0 0 1", FINGER_RANGES["rot"]),
            (f"{finger}_mcp", flex, FINGER_RANGES["mcp"]),
            (f"{finger}_pip", flex, FINGER_RANGES["pip"]),
            (f"{finger}_dip", flex, FINGER_RANGES["dip"]),
        ]
        parts.append(_digit(prefix, finger, f"{px} {FINGER_Y[finger]} 0", "1 0 0 0", joints, f"{finger}_tip"))
    thumb = [
        ("thumb_cmc", "0 0 1", THUMB_RANGES["cmc"]),
        ("thumb_axl", flex, THUMB_RANGES["axl"]),
        ("thumb_mcp", flex, THUMB_RANGES["mcp"]),
        ("thumb_ipl", flex, THUMB_RANGES["ipl"]),
    ]
    parts.append(_digit(prefix, "thumb", f"{-px} 0 0", "0 0 0 1", thumb, "thumb_tip"))
    return "".join(parts)


def joint_names(prefix: str = "") -> tuple[str, ...]:
    """The 16 hand joints in the embodiment spec's order."""
    names = [f"{f}_{j}" for f in FINGERS for j in ("mcp", "rot", "pip", "dip")]
    names += [f"thumb_{j}" for j in ("cmc", "axl", "mcp", "ipl")]
    return tuple(prefix + n for n in names)


def posture(closed: bool) -> tuple[float, ...]:
    """Open or closed (grasp) joint angles in :func:`joint_names` order."""
    finger, thumb = (CLOSED, THUMB_CLOSED) if closed else (OPEN, THUMB_OPEN)
    return tuple([finger[j] for _ in FINGERS for j in ("mcp", "rot", "pip", "dip")] + list(thumb.values()))


def actuators_xml(prefix: str = "", kp: float = 10.0, force: float = 8.0) -> str:
    """Position servos for the 16 hand joints."""
    return "".join(mjcf.position_servo(j, kp, (-2, 2.5), (-force, force)) for j in joint_names(prefix))
