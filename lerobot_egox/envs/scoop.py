"""Scoop: a scoop rests on the ledge of a litter box; collect litter from the box, dump it into the bin beside it,
put the scoop back on the ledge.

The scoop is a thin-floored dish (open at its front, +x) with a raised handle bar behind it; for an embodiment
whose tool is the scoop (Z1) the dish is the robot's tool and there is no free scoop. Litter particles are small
spheres dropped at random in the box. Score: the credits averaged: scoop grasped (touched by the robot and lifted
2 cm; not counted for a tool), particles collected (the most particles ever inside the lifted dish, as a fraction
of the :data:`SUCCESS_FRACTION` target, capped at 1), particles in the bin (same normalisation) and scoop returned
(resting upright on the ledge, released; a tool: held there). Success: at least :data:`SUCCESS_FRACTION` of the
particles in the bin and the scoop returned.

Variants. ``id``: 20-40 sand-coloured particles of radius 9 mm, the box at x 0.42 m, y -0.02 m (+-1 cm), the bin on
its left. ``ood``: 40-60 darker, smaller particles (radius 8 mm), the box moved (x 0.38-0.46 m, y -0.06..0.02 m),
the bin 3 cm further out, and a dimmer, warmer light from another direction.
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_egox.envs.dish import DISH, DISH_WALL, dish_geoms
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.tasks import (
    Evaluation,
    Task,
    bodies_touched_by_robot,
    open_box_xml,
    robot_body_mask,
    set_free_pose,
)

MAX_PARTICLES = 60
PARTICLE_RANGE = {"id": (20, 40), "ood": (40, 60)}
PARTICLE_RADIUS = {"id": 0.009, "ood": 0.008}
PARTICLE_RGBA = {"id": "0.85 0.78 0.6 1", "ood": "0.55 0.45 0.35 1"}
SUCCESS_FRACTION = 0.15
BOX_INNER = (0.09, 0.075)
BOX_WALL = 0.006
BOX_HEIGHT = 0.03
LEDGE_WIDTH = 0.1
BIN_INNER = (0.07, 0.07)
BIN_HEIGHT = 0.05
GRIP_X = -0.095  # handle centre in the scoop frame
GRIP_Z = 0.055
GRIP_HALF = (0.05, 0.013, 0.012)
PARK = (-1.5, 1.0)


def scoop_xml() -> str:
    """The free scoop body: the dish and a raised handle bar behind it; frame at the dish floor's bottom centre."""
    dx = DISH[0]
    t = 0.0015
    grip = 'density="150" rgba="0.9 0.45 0.2 1" condim="4" friction="1.2 0.02 0.002"'
    return (
        f'<body name="obj_scoop" pos="{PARK[0]} {PARK[1]} 0.1"><freejoint/>{dish_geoms("obj_scoop")}'
        f'<geom name="obj_scoop_post" type="box" pos="{-dx - t} 0 {(GRIP_Z + DISH_WALL) / 2}" '
        f'size="{t} 0.008 {(GRIP_Z - DISH_WALL) / 2 + 0.008}" {grip}/>'
        f'<geom name="obj_scoop_grip" type="box" pos="{GRIP_X} 0 {GRIP_Z}" '
        f'size="{GRIP_HALF[0]} {GRIP_HALF[1]} {GRIP_HALF[2]}" {grip}/></body>'
    )


def litter_box_xml() -> str:
    """The litter box (mocap) with a broad ledge along its right (-y) wall; origin at the floor's bottom centre."""
    box = open_box_xml("fix_litterbox", BOX_INNER, BOX_HEIGHT, "0.55 0.6 0.55 1", BOX_WALL)
    hx, hy = BOX_INNER
    ledge_y = -hy - BOX_WALL - LEDGE_WIDTH / 2
    ledge = (
        f'<geom name="fix_litterbox_ledge" type="box" pos="0 {ledge_y} {BOX_HEIGHT / 2}" '
        f'size="{hx + BOX_WALL} {LEDGE_WIDTH / 2} {BOX_HEIGHT / 2}" rgba="0.5 0.55 0.5 1"/>'
    )
    return box.replace("</body>", ledge + "</body>")


class ScoopTask(Task):
    """Scoop litter from the box into the bin and put the scoop back on the ledge."""

    name = "scoop"

    def __init__(self, variant: str, tool_body: str = "") -> None:
        super().__init__(variant, tool_body)
        self.scoop_body = tool_body or "obj_scoop"
        self.success_fraction = SUCCESS_FRACTION
        self.particles: list[str] = []
        self._robot: np.ndarray | None = None

    def xml(self) -> str:
        r, rgba = PARTICLE_RADIUS[self.variant], PARTICLE_RGBA[self.variant]
        parts = [litter_box_xml(), open_box_xml("fix_bin", BIN_INNER, BIN_HEIGHT, "0.25 0.25 0.3 1")]
        if not self.tool_body:
            parts.append(scoop_xml())
        for i in range(MAX_PARTICLES):
            parts.append(
                f'<body name="obj_p{i}" pos="{PARK[0]} {PARK[1] + 0.03 * i} 0.2"><freejoint/>'
                f'<geom name="obj_p{i}" type="sphere" size="{r}" density="800" rgba="{rgba}" condim="3" '
                'friction="0.5 0.005 0.0001"/></body>'
            )
        return "".join(parts)

    # ---- layout of the episode -----------------------------------------------------------------------------
    def box_pos(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return data.mocap_pos[model.body("fix_litterbox").mocapid[0]].copy()

    def bin_pos(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return data.mocap_pos[model.body("fix_bin").mocapid[0]].copy()

    def rest_pose(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Where the scoop rests: (x, y, z) of its frame on the ledge, dish toward +x."""
        box = self.box_pos(model, data)
        return box + np.array([0.03, -BOX_INNER[1] - BOX_WALL - LEDGE_WIDTH / 2, BOX_HEIGHT])

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        self._robot = robot_body_mask(model)
        if self.variant == "id":
            box = np.array([0.42 + rng.uniform(-0.01, 0.01), -0.02 + rng.uniform(-0.01, 0.01), TABLE_HEIGHT])
            bin_gap = 0.02
        else:
            box = np.array([rng.uniform(0.38, 0.46), rng.uniform(-0.06, 0.02), TABLE_HEIGHT])
            bin_gap = 0.05
        data.mocap_pos[model.body("fix_litterbox").mocapid[0]] = box
        bin_y = box[1] + BOX_INNER[1] + BOX_WALL + bin_gap + BIN_INNER[1] + 0.006
        data.mocap_pos[model.body("fix_bin").mocapid[0]] = (box[0], bin_y, TABLE_HEIGHT)
        rest = self.rest_pose(model, data)
        if not self.tool_body:
            set_free_pose(model, data, "obj_scoop", rest + np.array([0.0, 0.0, 1e-4]))
        lo, hi = PARTICLE_RANGE[self.variant]
        n = int(rng.integers(lo, hi + 1))
        r = PARTICLE_RADIUS[self.variant]
        self.particles = [f"obj_p{i}" for i in range(n)]
        hx, hy = BOX_INNER[0] - r, BOX_INNER[1] - r
        for i in range(MAX_PARTICLES):
            if i < n:
                layer = i // 30
                pos = (box[0] + rng.uniform(-hx, hx), box[1] + rng.uniform(-hy, hy), box[2] + 0.02 + 0.025 * layer)
            else:
                pos = (PARK[0], PARK[1] + 0.03 * i, r)
            set_free_pose(model, data, f"obj_p{i}", pos)
        self._scoop_rest_z = rest[2]
        self._grasped = False
        self._collected = 0.0
        self._particle_ids = np.array([model.body(p).id for p in self.particles])

    def particle_positions(self, data: mujoco.MjData) -> np.ndarray:
        """World positions of the litter particles, (n, 3)."""
        return data.xpos[self._particle_ids].copy()

    # ---- scoring -----------------------------------------------------------------------------------------
    def scoop_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        body = data.body(self.scoop_body)
        return body.xpos.copy(), body.xmat.reshape(3, 3).copy()

    def in_dish(self, data: mujoco.MjData) -> np.ndarray:
        """Per particle: inside the dish volume (in the scoop frame)."""
        pos, rot = self.scoop_pose(data)
        local = (data.xpos[self._particle_ids] - pos) @ rot
        dx, dy, _ = DISH
        return (
            (np.abs(local[:, 0]) < dx + 0.005)
            & (np.abs(local[:, 1]) < dy)
            & (local[:, 2] > 0)
            & (local[:, 2] < DISH_WALL + 0.02)
        )

    def in_bin(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        centre = self.bin_pos(model, data)
        rel = data.xpos[self._particle_ids] - centre
        return (np.abs(rel[:, 0]) < BIN_INNER[0]) & (np.abs(rel[:, 1]) < BIN_INNER[1]) & (rel[:, 2] < BIN_HEIGHT)

    def returned(self, model: mujoco.MjModel, data: mujoco.MjData, touched: set[int]) -> bool:
        """The scoop rests upright on the ledge and the robot has let go (a robot's own tool: is held there)."""
        pos, rot = self.scoop_pose(data)
        box = self.box_pos(model, data)
        ledge_y = box[1] - BOX_INNER[1] - BOX_WALL - LEDGE_WIDTH / 2
        on_ledge = abs(pos[1] - ledge_y) < LEDGE_WIDTH / 2 and abs(pos[0] - box[0]) < BOX_INNER[0] + BOX_WALL
        level = abs(pos[2] - (box[2] + BOX_HEIGHT)) < 0.01 and rot[2, 2] > 0.95
        released = bool(self.tool_body) or model.body(self.scoop_body).id not in touched
        return bool(on_ledge and level and released)

    def evaluate(self, model: mujoco.MjModel, data: mujoco.MjData) -> Evaluation:
        touched = bodies_touched_by_robot(model, data, self._robot)
        pos, _ = self.scoop_pose(data)
        lifted = pos[2] > self._scoop_rest_z + 0.02
        self._grasped |= bool(model.body(self.scoop_body).id in touched and lifted)
        n = len(self.particles)
        if lifted:
            self._collected = max(self._collected, float(self.in_dish(data).sum()) / n)
        in_bin = float(self.in_bin(model, data).sum()) / n
        held = bool(self.tool_body) or self._grasped  # a robot's own tool needs no grasp
        returned = self.returned(model, data, touched) and held
        credits = {
            "collected": min(1.0, self._collected / SUCCESS_FRACTION),
            "in_bin": min(1.0, in_bin / SUCCESS_FRACTION),
            "returned": float(returned),
        }
        if not self.tool_body:
            credits = {"grasped": float(self._grasped), **credits}
        success = in_bin >= SUCCESS_FRACTION and returned
        return Evaluation(float(np.mean(list(credits.values()))), bool(success), credits)

    @property
    def instruction(self) -> str:
        return "Scoop the litter from the box into the bin, then put the scoop back on the edge of the box."
