"""Z1 experts (its tool is the Scoop task's dish): the tool Scoop expert, and a spatula Sort expert.

Sort with a dish: slide the dish, tipped slightly front-down with its lip 4 mm under the table surface (the tool
does not collide with the table: a sharp lip), flat under a cube along one of its face normals, so that the cube
climbs onto the floor of the dish; lift it tipped back; carry it beside its container and turn the last joint
(a roll about the wrist axis) briskly, until the dish faces down with its open front lowest, so that the cube
drops out over the front lip into the container; lift the dish clear and turn it back.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs import scoop, sort
from lerobot_egox.envs.experts.base import UP, Expert, face_yaw, yaw_of
from lerobot_egox.envs.experts.scoop import ToolScoopExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.robots.z1 import BASE_POS, TOOL_PITCH

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

DISH_HALF_LENGTH, DISH_HALF_WIDTH, _ = scoop.DISH
CONTAINER_HALF = sort.CONTAINER_INNER + 0.006  # outer half width of a container (6 mm walls)
SETTLED_SPEED = 0.02  # m/s: a dumped cube moving slower than this has settled


def wrap(angle: float) -> float:
    """``angle`` wrapped to [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


class ToolSortExpert(Expert):
    """Sort with the Z1's dish: scoop each cube from the table, carry it over its container, roll it out.

    Per cube, the dish approaches along one of the cube's face normals (within :data:`MAX_HEADING` of the direction
    away from the arm base, and clear of the other cubes, containers and the distractor), so that the cube meets
    the dish's back wall square; the push stops the dish's lip short of any container. A cube that is not on the
    dish after a scoop, or left on the table after a dump, is tried again (at most :data:`TRIES` times in all).
    """

    PUSH_PITCH = 0.1  # rad, front down while sliding under a cube
    LIP_DEPTH = 0.004  # m, the lip below the table surface while sliding under (the tool ignores the table)
    PUSH_PAST = 0.03  # m, how far past the cube's centre the dish frame is pushed
    CARRY_PITCH = -0.8  # rad, tipped back while carrying: keeps the cube on the dish and the far containers reachable
    CARRY_HEIGHT = 0.13  # m, dish frame above the table while carrying (over the ood distractor)
    DUMP_HEIGHT = 0.09  # m, dish frame above the table (and over the container centre) while rolling the cube out
    DUMP_ROLL = -2.6  # rad about the wrist axis: the dish then faces down, its open front (left corner) lowest
    ROLL_SPEED = 0.7  # the roll's pace (as ``move`` speed): brisk, so that the cube drops out near the dish
    DUMP_OFFSET = (0.03, -0.035)  # m, dish frame from the container centre (along, left of the heading) ...
    REACH = 0.778  # m, ... as far as the dish reaches from the base axis, tipped back
    MAX_HEADING = np.radians(95)  # the largest approach heading away from the base direction (reach)
    TRIES = 2

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._tries = {i: self.TRIES for i in range(len(env.task_obj.blocks))}
        self._script = self.script()

    # ---- the world, from object states ------------------------------------------------------------------
    def _container(self, block: sort.Block) -> np.ndarray:
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        return data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]].copy()

    def _obstacles(self, exclude: int) -> list[tuple[np.ndarray, float]]:
        """Discs (centre xy, radius) the dish must not sweep: cubes on the table, containers, the distractor."""
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        out = []
        for i, block in enumerate(task.blocks):
            pos = data.body(block.body).xpos
            if i != exclude and not task.placed(model, data, block):
                out.append((pos[:2].copy(), block.half * np.sqrt(2)))
        grid = np.array([-1.0, 0.0, 1.0]) * CONTAINER_HALF
        for body in task.containers.values():
            centre = data.mocap_pos[model.body(body).mocapid[0]][:2]
            out += [(centre + np.array([gx, gy]), 0.01) for gx in grid for gy in grid]  # corners, edges, centre
        if task.variant == "ood":
            out.append((data.mocap_pos[model.body("fix_distractor").mocapid[0]][:2].copy(), 0.025))
        return out

    def _clearance(self, xy: np.ndarray, half: float, heading: float, obstacles) -> float:
        """The smallest gap between the dish's sweep (start behind the cube to the end of the push, and the cube
        pushed ahead) and an obstacle; negative where they overlap."""
        d = np.array([np.cos(heading), np.sin(heading)])
        behind = half + 2 * DISH_HALF_LENGTH + 0.04
        ahead = half + 0.04
        gap = np.inf
        for centre, radius in obstacles:
            rel = centre - xy
            along, across = rel @ d, abs(np.cross(d, rel))
            out_along = max(-behind - along, along - ahead, 0.0)
            out_across = max(across - DISH_HALF_WIDTH - 0.005, 0.0)
            gap = min(gap, np.hypot(out_along, out_across) - radius)
        return gap

    def _room_ahead(self, xy: np.ndarray, heading: float) -> float:
        """How far ahead of a cube's centre (along ``heading``) the dish's front lip can go before it meets a
        container (at most 0.2 m)."""
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        d = np.array([np.cos(heading), np.sin(heading)])
        across = np.array([-d[1], d[0]]) * (DISH_HALF_WIDTH + 0.003)
        lip = np.linspace(-1.0, 1.0, 5)[:, None] * across
        centres = [data.mocap_pos[model.body(body).mocapid[0]][:2] for body in task.containers.values()]
        for t in np.arange(0.0, 0.2, 0.002):
            points = xy + d * t + lip
            if any(np.any(np.all(np.abs(points - c) < CONTAINER_HALF + 0.003, axis=1)) for c in centres):
                return float(t)
        return 0.2

    def _choose(self) -> tuple[int, float] | None:
        """The next cube and approach heading: of the cubes left, the most clear approach (ties: farther cubes
        first, which clears the way for the cubes behind them)."""
        task, data = self.env.task_obj, self.env.data
        best = None
        for i, tries in self._tries.items():
            if tries <= 0:
                continue
            block = task.blocks[i]
            body = data.body(block.body)
            xy = body.xpos[:2].copy()
            away = np.arctan2(xy[1] - BASE_POS[1], xy[0] - BASE_POS[0])
            yaw = face_yaw(yaw_of(body.xmat.reshape(3, 3)))
            obstacles = self._obstacles(i)
            for k in range(4):
                heading = wrap(yaw + k * np.pi / 2)
                off = abs(wrap(heading - away))
                if off > self.MAX_HEADING:
                    continue
                gap = min(self._clearance(xy, block.half, heading, obstacles), 0.02)
                key = (gap, np.linalg.norm(xy - BASE_POS[:2]) - off * 0.05)
                if best is None or key > best[0]:
                    best = (key, i, heading)
        return None if best is None else (best[1], best[2])

    def _on_dish(self, block: sort.Block) -> bool:
        """Whether a cube rides on the lifted dish (in the dish frame, above its floor, within its walls)."""
        tool = self.env.world_from_site(self.ee.ee_site)
        local = tool[:3, :3].T @ (self.env.data.body(block.body).xpos - tool[:3, 3])
        within = abs(local[0]) < DISH_HALF_LENGTH + 0.01 and abs(local[1]) < DISH_HALF_WIDTH
        return bool(within and 0.0 < local[2] < 0.06 and tool[2, 3] > TABLE_HEIGHT + 0.05)

    def _on_table(self, block: sort.Block) -> bool:
        """Whether a cube rests on the table, clear of every container (where it can be scooped again)."""
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        pos = data.body(block.body).xpos
        if pos[2] > TABLE_HEIGHT + block.half + 0.005:
            return False
        margin = CONTAINER_HALF + block.half + 0.01
        return all(
            np.any(np.abs(pos[:2] - data.mocap_pos[model.body(body).mocapid[0]][:2]) > margin)
            for body in task.containers.values()
        )

    # ---- the script ---------------------------------------------------------------------------------------
    def plan(self) -> bool:
        return next(self._script, False)

    def script(self) -> Iterator[bool]:
        """Per cube (:meth:`_choose`): scoop it; if it rides on the dish, dump it and wait for it to settle; a cube
        no longer on the table is not tried again. Each ``yield`` ends one plan."""
        task = self.env.task_obj
        while (choice := self._choose()) is not None:
            index, heading = choice
            self._tries[index] -= 1
            block = task.blocks[index]
            self._scoop(block, heading)
            yield True
            if not self._on_dish(block):
                continue
            self._dump(block)
            yield True
            while np.linalg.norm(self.env.data.body(block.body).cvel[3:]) > SETTLED_SPEED:
                self.grip(0.0, steps=2)  # wait for the cube to settle
                yield True
            if not self._on_table(block):
                self._tries[index] = 0  # in (or on) its container: not to be scooped from there

    def _scoop(self, block: sort.Block, heading: float) -> None:
        """Come down behind the cube, slide the dish under it along ``heading``, lift it tipped back."""
        pos = self.env.data.body(block.body).xpos.copy()
        d = np.array([np.cos(heading), np.sin(heading), 0.0])
        pitch = self.PUSH_PITCH + self.rng.uniform(-0.02, 0.02)
        push = geometry.rot_z(heading) @ geometry.rot_y(pitch)
        low = TABLE_HEIGHT + DISH_HALF_LENGTH * np.sin(pitch) - self.LIP_DEPTH
        start = pos - d * (block.half + DISH_HALF_LENGTH + 0.025)
        start[2] = low
        room = self._room_ahead(pos[:2], heading) - DISH_HALF_LENGTH - 0.005  # the lip stops short of a container
        end = pos + d * min(self.PUSH_PAST + self.rng.uniform(-0.005, 0.005), room)
        end[2] = low
        self.move(start + UP * 0.09 + self.jitter(), push, speed=0.45)
        self.move(start, speed=0.25)
        self.move(end, speed=0.15)
        self.move(end + UP * 0.006, geometry.rot_z(heading) @ geometry.rot_y(-0.2), speed=0.08)
        lifted = np.array([*end[:2], TABLE_HEIGHT + self.CARRY_HEIGHT])
        self.move(lifted, geometry.rot_z(heading) @ geometry.rot_y(-0.4), speed=0.25)

    def _dump(self, block: sort.Block) -> None:
        """Carry the cube over its container, roll it out over the dish's front lip, lift the dish clear."""
        container = self._container(block)
        towards = np.arctan2(container[1] - BASE_POS[1], container[0] - BASE_POS[0])
        carry = geometry.rot_z(towards) @ geometry.rot_y(self.CARRY_PITCH)
        roll = self.DUMP_ROLL + self.rng.uniform(-0.05, 0.05)
        # A roll about the last joint's axis, which lies along rot_y(-TOOL_PITCH) x in the dish frame.
        dumped = carry @ geometry.rot_y(-TOOL_PITCH) @ geometry.rot_x(roll) @ geometry.rot_y(TOOL_PITCH)
        heading = geometry.rot_z(towards)[:2, :2]
        over_xy = container[:2] + heading @ np.asarray(self.DUMP_OFFSET)
        reach = np.linalg.norm(over_xy - BASE_POS[:2])
        over_xy = BASE_POS[:2] + (over_xy - BASE_POS[:2]) * min(1.0, self.REACH / reach)
        over = np.array([*over_xy, TABLE_HEIGHT + self.DUMP_HEIGHT]) + self.jitter()
        self.move(over + UP * (self.CARRY_HEIGHT - self.DUMP_HEIGHT), carry, speed=0.35)
        self.move(over, speed=0.2)
        self.move(over, dumped, speed=self.ROLL_SPEED)
        self.grip(0.0, steps=4)  # hold while the cube falls
        self.move(over + UP * 0.05, speed=0.2)
        self.move(over + UP * 0.05, carry, speed=self.ROLL_SPEED)


# The expert of each task, by task name (registered in lerobot_egox.envs.registration).
EXPERTS = {
    "sort": ToolSortExpert,
    "scoop": ToolScoopExpert,
}
