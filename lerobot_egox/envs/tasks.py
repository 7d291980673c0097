"""The task interface shared by Sort and Scoop, and the object-state and fixture helpers tasks use.

Naming contract inside the compiled model: movable task objects are bodies named ``obj_*`` (free joints), fixtures
(containers, boxes, bins) are mocap bodies named ``fix_*``; every other non-world body belongs to the robot.
Scores read object states only (poses, and contacts between an object and the robot).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import mujoco
import numpy as np

# The held-out lighting of every ``ood`` variant: a warm key light from the side.
OOD_LIGHT = '<light pos="0.9 -0.6 2.0" dir="-0.4 0.3 -1" diffuse="0.6 0.5 0.35"/>'


@dataclass
class Evaluation:
    """The task outcome at one instant: normalised score in [0, 1], success, and the per-substep credits."""

    score: float
    is_success: bool
    credits: dict[str, float] = field(default_factory=dict)


class Task(abc.ABC):
    """A tabletop task: its bodies as MJCF, its randomisation per episode and its scoring; registered with
    :func:`lerobot_egox.envs.registration.register_task`."""

    name: str = ""

    def __init__(self, variant: str, tool_body: str = "") -> None:
        """``tool_body`` names the robot's rigid tool body (:attr:`RobotModel.tool_body`), if it has one."""
        if variant not in ("id", "ood"):
            raise ValueError(f"variant must be 'id' or 'ood', got {variant!r}")
        self.variant = variant
        self.tool_body = tool_body

    @abc.abstractmethod
    def xml(self) -> str:
        """MJCF bodies placed in the worldbody (every object the variant can use)."""

    def lighting(self) -> str:
        """The key light (MJCF) replacing the scene default: ``ood`` variants use a warm light from the side."""
        return OOD_LIGHT if self.variant == "ood" else ""

    @abc.abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Randomise the episode: place objects and fixtures, set colours, clear the running credits."""

    @abc.abstractmethod
    def evaluate(self, model: mujoco.MjModel, data: mujoco.MjData) -> Evaluation:
        """Update the running credits from the current object states and return the outcome."""

    @property
    @abc.abstractmethod
    def instruction(self) -> str:
        """A natural-language description of the current episode's goal."""


def free_joint_qpos(model: mujoco.MjModel, body: str) -> slice:
    """The 7 qpos entries (xyz, quat wxyz) of a free body."""
    adr = model.jnt_qposadr[model.body(body).jntadr[0]]
    return slice(adr, adr + 7)


def set_free_pose(model: mujoco.MjModel, data: mujoco.MjData, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Place a free body and zero its velocity."""
    sl = free_joint_qpos(model, body)
    data.qpos[sl] = [*pos, *quat]
    dadr = model.jnt_dofadr[model.body(body).jntadr[0]]
    data.qvel[dadr : dadr + 6] = 0.0


def robot_body_mask(model: mujoco.MjModel) -> np.ndarray:
    """Boolean per body: True for bodies of the robot (not world, not ``obj_*``, not ``fix_*``)."""
    mask = np.zeros(model.nbody, dtype=bool)
    for b in range(1, model.nbody):
        name = model.body(b).name
        mask[b] = not (name.startswith("obj_") or name.startswith("fix_"))
    return mask


def bodies_touched_by_robot(model: mujoco.MjModel, data: mujoco.MjData, robot_bodies: np.ndarray) -> set[int]:
    """Ids of non-robot bodies currently in contact with a robot geom."""
    touched: set[int] = set()
    for i in range(data.ncon):
        b1 = model.geom_bodyid[data.contact.geom1[i]]
        b2 = model.geom_bodyid[data.contact.geom2[i]]
        if robot_bodies[b1] and not robot_bodies[b2]:
            touched.add(int(b2))
        elif robot_bodies[b2] and not robot_bodies[b1]:
            touched.add(int(b1))
    return touched


def open_box_xml(name: str, inner_half: tuple[float, float], height: float, rgba: str, wall: float = 0.006) -> str:
    """A mocap open-top box (floor + four walls) whose body origin is at the centre of its floor's underside."""
    hx, hy = inner_half
    t = wall / 2
    h = height / 2
    geoms = [
        f'<geom name="{name}_floor" type="box" pos="0 0 {t}" size="{hx + wall} {hy + wall} {t}" rgba="{rgba}"/>',
        f'<geom name="{name}_wx0" type="box" pos="{hx + t} 0 {h}" size="{t} {hy + wall} {h}" rgba="{rgba}"/>',
        f'<geom name="{name}_wx1" type="box" pos="{-hx - t} 0 {h}" size="{t} {hy + wall} {h}" rgba="{rgba}"/>',
        f'<geom name="{name}_wy0" type="box" pos="0 {hy + t} {h}" size="{hx} {t} {h}" rgba="{rgba}"/>',
        f'<geom name="{name}_wy1" type="box" pos="0 {-hy - t} {h}" size="{hx} {t} {h}" rgba="{rgba}"/>',
    ]
    return f'<body name="{name}" mocap="true">{"".join(geoms)}</body>'
