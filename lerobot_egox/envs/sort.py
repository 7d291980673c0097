"""Sort: 2-4 coloured blocks, randomly placed and rotated in a rectangle, go into the container of their colour.

Score: per block, three credits (touched by the robot, lifted 3 cm, resting inside its container and released),
averaged over blocks. Success: every block placed.

Variants. ``id``: colours red/green/blue/yellow, 4.4 cm cubes, blocks in x 0.30-0.42 m, y -0.16..0.16 m, a row of
containers at x 0.58 m. ``ood``: held-out colours (orange/purple/cyan/pink), cube sizes 3.6-5.0 cm, blocks placed
outside the training rectangle (x 0.25-0.30 or 0.42-0.46 m), containers moved 5 cm closer with lateral jitter,
a grey distractor cylinder on the table, and a dimmer, warmer light from another direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.tasks import (
    Evaluation,
    Task,
    bodies_touched_by_robot,
    open_box_xml,
    robot_body_mask,
    set_free_pose,
)

MAX_BLOCKS = 4
COLORS = {
    "id": {"red": (0.85, 0.15, 0.15), "green": (0.15, 0.7, 0.2), "blue": (0.15, 0.3, 0.9), "yellow": (0.95, 0.85, 0.1)},
    "ood": {"orange": (1.0, 0.5, 0.0), "purple": (0.55, 0.2, 0.75), "cyan": (0.1, 0.85, 0.85), "pink": (1.0, 0.5, 0.7)},
}
BLOCK_HALF = {"id": (0.022, 0.022, 0.022, 0.022), "ood": (0.018, 0.025, 0.02, 0.024)}
CONTAINER_INNER = 0.055
CONTAINER_HEIGHT = 0.035
LIFT_HEIGHT = 0.03
PARK = (-1.5, 0.0)


@dataclass
class Block:
    body: str
    color: str
    half: float


class SortTask(Task):
    """Put each coloured block into the container of the same colour."""

    name = "sort"

    def __init__(self, variant: str, tool_body: str = "") -> None:
        super().__init__(variant, tool_body)
        self.blocks: list[Block] = []
        self.containers: dict[str, str] = {}
        self._robot: np.ndarray | None = None

    def xml(self) -> str:
        parts = []
        for i, half in enumerate(BLOCK_HALF[self.variant]):
            parts.append(
                f'<body name="obj_block{i}" pos="{PARK[0]} {PARK[1] + 0.2 * i} 0.1"><freejoint/>'
                f'<geom name="obj_block{i}" type="box" size="{half} {half} {half}" density="500" condim="4" '
                f'friction="1.2 0.02 0.002" rgba="1 1 1 1"/></body>'
            )
        for i in range(MAX_BLOCKS):
            parts.append(
                open_box_xml(f"fix_container{i}", (CONTAINER_INNER, CONTAINER_INNER), CONTAINER_HEIGHT, "1 1 1 1")
            )
        if self.variant == "ood":
            parts.append(
                '<body name="fix_distractor" mocap="true"><geom name="fix_distractor" type="cylinder" '
                'size="0.025 0.04" pos="0 0 0.04" rgba="0.5 0.5 0.5 1"/></body>'
            )
        return "".join(parts)

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        self._robot = robot_body_mask(model)
        n = int(rng.integers(2, MAX_BLOCKS + 1))
        palette = COLORS[self.variant]
        colors = list(rng.permutation(list(palette))[:n])
        halves = BLOCK_HALF[self.variant]
        # Containers: a row in front of the blocks, in random colour order.
        x_row, jitter = (0.58, 0.0) if self.variant == "id" else (0.53, 0.02)
        ys = (np.arange(n) - (n - 1) / 2) * 0.15
        self.containers = {}
        for i in range(MAX_BLOCKS):
            body = model.body(f"fix_container{i}")
            mocap = body.mocapid[0]
            if i < n:
                pos = (x_row + rng.uniform(-jitter, jitter), ys[i] + rng.uniform(-jitter, jitter), TABLE_HEIGHT)
                rgb = palette[colors[i]]
                self.containers[colors[i]] = body.name
            else:
                pos, rgb = (PARK[0], -1.0 - 0.3 * i, 0.0), (0.5, 0.5, 0.5)
            data.mocap_pos[mocap] = pos
            for g in range(model.ngeom):
                if model.geom_bodyid[g] == body.id:
                    model.geom_rgba[g] = (*rgb, 1.0)
        # Blocks: rejection sampling with a minimum spacing.
        order = rng.permutation(colors)
        placed: list[np.ndarray] = []
        self.blocks = []
        for i in range(MAX_BLOCKS):
            body = f"obj_block{i}"
            if i >= n:
                set_free_pose(model, data, body, (PARK[0], 1.0 + 0.2 * i, halves[i]))
                continue
            xy = self._sample_xy(rng, placed)
            placed.append(xy)
            set_free_pose(
                model,
                data,
                body,
                (*xy, TABLE_HEIGHT + halves[i] + 1e-4),
                geometry.quat_from_matrix(geometry.rot_z(rng.uniform(-np.pi, np.pi))),
            )
            model.geom_rgba[model.geom(body).id] = (*palette[order[i]], 1.0)
            self.blocks.append(Block(body, str(order[i]), halves[i]))
        if self.variant == "ood":
            data.mocap_pos[model.body("fix_distractor").mocapid[0]] = (*self._sample_xy(rng, placed), TABLE_HEIGHT)
        self._touched = np.zeros(n, dtype=bool)
        self._lifted = np.zeros(n, dtype=bool)

    def _sample_xy(self, rng: np.random.Generator, placed: list[np.ndarray]) -> np.ndarray:
        for _ in range(1000):
            if self.variant == "id":
                xy = np.array([rng.uniform(0.30, 0.42), rng.uniform(-0.16, 0.16)])
            else:
                x = rng.uniform(0.25, 0.30) if rng.random() < 0.5 else rng.uniform(0.42, 0.46)
                xy = np.array([x, rng.uniform(-0.2, 0.2)])
            if all(np.linalg.norm(xy - p) > 0.085 for p in placed):
                return xy
        raise RuntimeError("could not place the blocks without overlap")

    def placed(self, model: mujoco.MjModel, data: mujoco.MjData, block: Block) -> bool:
        """Whether a block rests inside its container (below the rim, within the walls)."""
        pos = data.body(block.body).xpos
        center = data.mocap_pos[model.body(self.containers[block.color]).mocapid[0]]
        inside = np.all(np.abs(pos[:2] - center[:2]) < CONTAINER_INNER)
        return bool(inside and pos[2] < center[2] + CONTAINER_HEIGHT + block.half * 0.5)

    def evaluate(self, model: mujoco.MjModel, data: mujoco.MjData) -> Evaluation:
        touched = bodies_touched_by_robot(model, data, self._robot)
        placed = np.zeros(len(self.blocks), dtype=bool)
        for i, block in enumerate(self.blocks):
            body_id = model.body(block.body).id
            self._touched[i] |= body_id in touched
            self._lifted[i] |= data.body(block.body).xpos[2] > TABLE_HEIGHT + block.half + LIFT_HEIGHT
            placed[i] = self.placed(model, data, block) and body_id not in touched
        credits = {
            "touched": float(self._touched.mean()),
            "lifted": float(self._lifted.mean()),
            "placed": float(placed.mean()),
        }
        return Evaluation(float(np.mean(list(credits.values()))), bool(placed.all()), credits)

    @property
    def instruction(self) -> str:
        colors = ", ".join(b.color for b in self.blocks)
        return f"Put each block ({colors}) into the container of its colour."
