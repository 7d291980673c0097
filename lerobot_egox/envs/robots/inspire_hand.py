"""An Inspire-like five-finger hand (6 actuators, 12 joints) built from capsules, for the Unitree G1.

Hand frame (the EE frame): origin at the palm face centre, x along the fingers, z out of the palm (toward a grasped
object). Four fingers (index, middle, ring, pinky; 19 mm apart) sit at the palm's distal edge, each a proximal link
(actuated ``<side>_<finger>``) and an intermediate link that follows it (``<side>_<finger>_intermediate`` =
1.064 x proximal - 0.045, the Inspire mimic law). The thumb sits at the palm's proximal edge facing the fingers:
``<side>_thumb_yaw`` swings it about the palm normal, ``<side>_thumb_pitch`` flexes it, and its intermediate and
distal links follow the pitch (1.334 x and 0.667 x). Positive flexion curls a digit toward the palm normal (+z), so
closing the hand squeezes an object between the finger pads and the thumb pad; the servos are force-limited.
"""

from __future__ import annotations

from functools import partial

from lerobot_egox.envs import mjcf
from lerobot_egox.envs.robot import Coupling, EndEffector

FINGERS = ("index", "middle", "ring", "pinky")
FINGER_Y = {"index": 0.0285, "middle": 0.0095, "ring": -0.0095, "pinky": -0.0285}  # on the index side of +y
PROXIMAL = 0.038  # finger proximal link length (the real hand's 0.032, scaled 1.2x to pinch 3.6-5 cm cubes)
TIP = {"index": 0.054, "middle": 0.058, "ring": 0.054, "pinky": 0.044}  # intermediate link to the tip (1.2x)
THUMB = (0.025, 0.02, 0.02)  # thumb proximal, intermediate, distal link lengths
RADIUS = 0.008
PALM_HALF = (0.035, 0.038, 0.012)
FINGER_RANGE = (0.0, 1.47)
THUMB_YAW_RANGE = (0.0, 1.308)
THUMB_PITCH_RANGE = (0.0, 0.6)
THUMB_BASE_FLEX = 1.0  # the thumb's proximal link leaves the palm already bent this far toward the palm normal
THUMB_YAW_FACING = 0.654  # thumb yaw at which the thumb points straight back, facing the fingers across the palm
# Mimic couplings of the Inspire hand: (follower suffix, leader suffix, ratio, offset).
FINGER_COUPLING = (1.064, -0.045)
THUMB_COUPLING = (("thumb_intermediate", 1.334), ("thumb_distal", 0.667))
# Home: the fingers just flexed so that their intermediate joints sit at zero (their reference pose).
HOME_FINGER = -FINGER_COUPLING[1] / FINGER_COUPLING[0]
OPEN = {"thumb_yaw": THUMB_YAW_FACING, "thumb_pitch": 0.05, "finger": 0.25}
CLOSED = {"thumb_yaw": THUMB_YAW_FACING, "thumb_pitch": 0.6, "finger": 1.47}
CONTACT = 'condim="4" friction="1.5 0.02 0.002" solref="0.01 1" priority="1"'
CAPSULE = f'type="capsule" size="{RADIUS}" rgba="0.75 0.75 0.78 1" mass="0.015" {CONTACT}'


def joint_names(side: str) -> tuple[str, ...]:
    """The 6 actuated hand joints of ``side`` in the embodiment spec's order."""
    return tuple(f"{side}_{j}" for j in ("thumb_yaw", "thumb_pitch", *FINGERS))


def keypoint_sites(side: str) -> tuple[str, ...]:
    """Fingertip sites in the spec's keypoint order (thumb, index, middle, ring, little)."""
    return tuple(f"{side}_{d}_tip" for d in ("thumb", "index", "middle", "ring", "little"))


def coupling(side: str) -> tuple[Coupling, ...]:
    """The :attr:`EndEffector.coupled` entries of ``side``'s hand."""
    ratio, offset = FINGER_COUPLING
    rows = [Coupling(f"{side}_{f}_intermediate", f"{side}_{f}", ratio, offset) for f in FINGERS]
    rows += [Coupling(f"{side}_{name}", f"{side}_thumb_pitch", r, 0.0) for name, r in THUMB_COUPLING]
    return tuple(rows)


_joint = partial(mjcf.joint, armature=0.002, damping=0.05)  # finger joints: light, lightly damped


def _follower(ratio: float, offset: float, leader: tuple[float, float]) -> tuple[float, float]:
    """The range of a coupled joint: its leader's range through the coupling, with a margin."""
    lo, hi = sorted((offset + ratio * leader[0], offset + ratio * leader[1]))
    return lo - 0.05, hi + 0.05


def hand_xml(side: str) -> str:
    """The hand's geoms and bodies, placed inside the wrist body; the hand frame is that body's frame."""
    px, py, pz = PALM_HALF
    flex = "0 -1 0"  # positive flexion curls a digit toward the palm normal (+z)
    mirror = 1.0 if side == "left" else -1.0  # the index finger is on +y for the left hand, -y for the right
    ratio, offset = FINGER_COUPLING
    parts = [
        f'<geom name="{side}_palm" type="box" pos="0 0 {-pz}" size="{px} {py} {pz}" rgba="0.7 0.7 0.73 1" '
        f'mass="0.25" {CONTACT}/>',
        f'<site name="{side}_palm_site" size="0.006" rgba="0 1 1 1"/>',
    ]
    for finger in FINGERS:
        name = f"{side}_{finger}"
        inter = _joint(f"{name}_intermediate", flex, _follower(ratio, offset, FINGER_RANGE))
        tip = "little" if finger == "pinky" else finger
        parts.append(
            f'<body name="{name}_proximal" pos="{px} {mirror * FINGER_Y[finger]} 0" gravcomp="1">'
            f"{_joint(name, flex, FINGER_RANGE)}"
            f'<geom name="{name}_proximal" fromto="0 0 0 {PROXIMAL} 0 0" {CAPSULE}/>'
            f'<body name="{name}_intermediate" pos="{PROXIMAL} 0 0" gravcomp="1">{inter}'
            f'<geom name="{name}_intermediate" fromto="0 0 0 {TIP[finger] - RADIUS} 0 0" {CAPSULE}/>'
            f'<site name="{side}_{tip}_tip" pos="{TIP[finger]} 0 0" size="0.004" rgba="1 0.8 0 1"/>'
            "</body></body>"
        )
    l1, l2, l3 = THUMB
    yaw0 = mirror * THUMB_YAW_FACING  # the thumb base is turned so that the facing yaw points it straight back
    (mid, r_mid), (dist, r_dist) = THUMB_COUPLING
    parts.append(
        f'<body name="{side}_thumb_base" pos="{-px} 0 0" axisangle="0 0 1 {3.141593 + yaw0:.6f}" gravcomp="1">'
        f"{_joint(f'{side}_thumb_yaw', f'0 0 {-mirror}', THUMB_YAW_RANGE)}"
        f'<geom name="{side}_thumb_base" type="sphere" size="{RADIUS + 0.002}" rgba="0.75 0.75 0.78 1" mass="0.015" '
        f"{CONTACT}/>"
        f'<body name="{side}_thumb_proximal" axisangle="{flex} {THUMB_BASE_FLEX}" gravcomp="1">'
        f"{_joint(f'{side}_thumb_pitch', flex, THUMB_PITCH_RANGE)}"
        f'<geom name="{side}_thumb_proximal" fromto="0 0 0 {l1} 0 0" {CAPSULE}/>'
        f'<body name="{side}_{mid}" pos="{l1} 0 0" gravcomp="1">'
        f"{_joint(f'{side}_{mid}', flex, _follower(r_mid, 0.0, THUMB_PITCH_RANGE))}"
        f'<geom name="{side}_{mid}" fromto="0 0 0 {l2} 0 0" {CAPSULE}/>'
        f'<body name="{side}_{dist}" pos="{l2} 0 0" gravcomp="1">'
        f"{_joint(f'{side}_{dist}', flex, _follower(r_dist, 0.0, THUMB_PITCH_RANGE))}"
        f'<geom name="{side}_{dist}" fromto="0 0 0 {l3 - RADIUS} 0 0" {CAPSULE}/>'
        f'<site name="{side}_thumb_tip" pos="{l3} 0 0" size="0.004" rgba="1 0.8 0 1"/>'
        "</body></body></body></body>"
    )
    return "".join(parts)


def posture(closed: bool) -> tuple[float, ...]:
    """Open or closed (grasp) angles of the actuated joints in :func:`joint_names` order."""
    p = CLOSED if closed else OPEN
    return (p["thumb_yaw"], p["thumb_pitch"], *(p["finger"] for _ in FINGERS))


def home(side: str) -> dict[str, float]:
    """Initial angles of every hand joint (followers included): thumb facing the fingers, all links straight."""
    values = dict(zip(joint_names(side), (THUMB_YAW_FACING, 0.0, *(HOME_FINGER for _ in FINGERS)), strict=True))
    return values | {follower: 0.0 for follower, *_ in coupling(side)}


def actuators_xml(side: str, kp: float = 60.0, force: float = 15.0) -> str:
    """Force-limited position servos for the 6 actuated joints: a closed set-point on an object squeezes it."""
    return "".join(mjcf.position_servo(j, kp, (-0.1, 1.6), (-force, force)) for j in joint_names(side))


def contact_exclude_xml(side: str, wrist_body: str) -> str:
    """Contact exclusions (inside ``<contact>``) between the thumb's links and the palm or the wrist body."""
    thumb = [f"{side}_thumb_base", f"{side}_thumb_proximal", *(f"{side}_{name}" for name, _ in THUMB_COUPLING)]
    return mjcf.excludes((a, b) for a in (f"{side}_hand", wrist_body) for b in thumb)


def effector(side: str, arm_joints: tuple[str, ...], grasp_depth: float) -> EndEffector:
    """The end effector of ``side``: the arm joints given, this hand's joints, sites, postures and couplings."""
    return EndEffector(
        side=side,
        arm_joints=arm_joints,
        ee_site=f"{side}_palm_site",
        keypoint_sites=keypoint_sites(side),
        ee_joints=joint_names(side),
        open_posture=posture(closed=False),
        closed_posture=posture(closed=True),
        coupled=coupling(side),
        grasp_depth=grasp_depth,
    )
