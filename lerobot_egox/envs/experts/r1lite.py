"""R1 Lite experts: the mobile base drives up to the table and shifts toward each piece of work (body-pose
action); the arms do the rest with top-down gripper grasps (Sort) and a grasp of the scoop's handle (Scoop).

While the body moves, the arms that are not moving keep their targets fixed relative to the body (they ride
along), so that a resting arm stays in its ready posture wherever the base goes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs.experts.base import BODY, SPEED, Expert
from lerobot_egox.envs.experts.scoop import ScoopExpert, ScoopTuning
from lerobot_egox.envs.experts.sort import SortExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.robots.r1lite import START

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

STANCE_X = -0.18  # world x of the base at the table: its front stays behind the table's near edge
BODY_SPEED = 0.3  # m/s of the base


class BodyRidingExpert(Expert):
    """An expert whose resting arms (and their home poses) move with the body during body moves."""

    def _body_key(self, x: float, y: float, yaw: float) -> None:
        """Queue a body key pose that puts the base at world (x, y) turned ``yaw``."""
        fu0 = self._home[BODY]
        offset = fu0[0] - np.array([*START, 0.0])  # F_u's position relative to the base, at yaw 0
        pos = np.array([x, y, 0.0]) + geometry.rot_z(yaw) @ offset
        self.move_body(pos, yaw, speed=BODY_SPEED)

    def act(self) -> np.ndarray:
        """The next EgoX action; a body step carries the arms' targets and home poses along with the body."""
        before = self._current[BODY]
        action = super().act()
        after = self._current[BODY]
        if after is not before:
            delta = geometry.se3(after[1], after[0]) @ geometry.se3_inverse(geometry.se3(before[1], before[0]))
            for ee in self.env.robot.end_effectors:
                pos, rot, grip = self._current[ee.side]
                self._current[ee.side] = (delta[:3, :3] @ pos + delta[:3, 3], delta[:3, :3] @ rot, grip)
                home_pos, home_rot = self._home[ee.side]
                self._home[ee.side] = (delta[:3, :3] @ home_pos + delta[:3, 3], delta[:3, :3] @ home_rot)
            action = self.action()
        return action


class R1LiteSortExpert(BodyRidingExpert, SortExpert):
    """Sort: drive up to the table; per block, shift the base sideways so that the block and its container both
    lie in the comfortable lateral band of the arm that moves it (inward of its shoulder); where no base position
    serves both, shift for the grasp and again, carrying the block, for the place."""

    PACE = 1.3  # the arm moves this much faster than the default expert pace, ...
    GRIP_PACE = 0.6  # ... and the stiff gripper closes and opens in this fraction of the default time
    GRASP_BAND = (0.15, 0.33)  # comfortable inward offsets of a block from the shoulder, metres
    PLACE_BAND = (0.12, 0.28)  # ... and of a container (farther away, so a narrower band)
    NEAR = 0.12  # a block is grasped at least this far ahead of the shoulder: the base backs off for near ones

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._stance_x = STANCE_X + rng.uniform(-0.02, 0.0)
        shoulder = env.data.body(f"{env.robot.end_effectors[0].side}_arm_link2").xpos - env.data.body("base").xpos
        self._shoulder = np.abs(shoulder[:2])  # (ahead of, beside) the base origin
        self._next_side = self.side
        self._place: tuple[float, float] | None = None

    def move(self, pos, rot: np.ndarray | None = None, grip: float | None = None, speed: float = SPEED) -> None:
        super().move(pos, rot, grip, speed * self.PACE)

    def grip(self, value: float, steps: int = 8) -> None:
        super().grip(value, steps=round(steps * self.GRIP_PACE))

    def grasp_yaw(self, xy: np.ndarray, yaw: float, others: list[np.ndarray]) -> float:
        """:meth:`SortExpert.grasp_yaw` with the containers as obstacles too: the open fingers of a gripper reach
        farther out than a hand's, and would catch a container wall next to a block near the row."""
        model, data = self.env.model, self.env.data
        containers = [data.mocap_pos[model.body(c).mocapid[0]][:2] for c in self.env.task_obj.containers.values()]
        return SortExpert.grasp_yaw(xy, yaw, [*others, *containers])

    def side_for(self, block_xy: np.ndarray, container_xy: np.ndarray) -> str:
        """The arm chosen with the base position for this block (:meth:`_stances`)."""
        return self._next_side

    def _band(self, side: str, y: float, band: tuple[float, float]) -> tuple[float, float]:
        """The base y interval that puts world ``y`` in ``band`` inward of ``side``'s shoulder."""
        s = 1.0 if side == "left" else -1.0
        ends = (y + s * (band[0] - self._shoulder[1]), y + s * (band[1] - self._shoulder[1]))
        return min(ends), max(ends)

    def _best_side(self, block_y: float, container_y: float) -> tuple[float, str, tuple, tuple]:
        """(gap, side, grasp interval, place interval) of the arm whose base y intervals for the grasp and for the
        place overlap most (gap < 0) or miss each other least."""
        options = []
        for side in ("left", "right"):
            grasp = self._band(side, block_y, self.GRASP_BAND)
            place = self._band(side, container_y, self.PLACE_BAND)
            options.append((max(grasp[0], place[0]) - min(grasp[1], place[1]), side, grasp, place))
        return min(options)

    def _stances(self, block_y: float, container_y: float) -> tuple[str, float, float | None]:
        """(side, base y for the grasp, base y for the place or None if the grasp stance serves it)."""
        gap, side, (lo_g, hi_g), (lo_p, hi_p) = self._best_side(block_y, container_y)
        if gap <= 0:
            lo, hi = max(lo_g, lo_p), min(hi_g, hi_p)
            return side, lo + (hi - lo) * self.rng.uniform(0.3, 0.7), None
        grasp_y = float(np.clip((lo_p + hi_p) / 2, lo_g, hi_g))  # the grasp stance nearest the place interval
        return side, grasp_y, float(np.clip(grasp_y, lo_p, hi_p))

    def _way(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """World positions of block ``index`` and of its container."""
        task, data, model = self.env.task_obj, self.env.data, self.env.model
        block = task.blocks[index]
        return data.body(block.body).xpos.copy(), data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]]

    def plan(self) -> bool:
        yaw = self.rng.uniform(-0.05, 0.05)
        if self._holding is None:
            if self._todo:
                block, container = self._way(self._todo[0])
                self._next_side, grasp_y, place_y = self._stances(block[1], container[1])
                grasp_x = min(self._stance_x, block[0] - self.NEAR - self._shoulder[0])
                self._body_key(grasp_x, grasp_y, yaw)
                far = grasp_x < self._stance_x - 0.01
                self._place = (self._stance_x, grasp_y if place_y is None else place_y) if far or place_y else None
            return super().plan()
        # Place (as SortExpert), with the base shifting first where planned; the arm goes home only to clear the
        # way for the other arm.
        if self._place is not None:
            self._body_key(*self._place, yaw)
            self._place = None
        block, self._holding = self._holding, None
        data = self.env.data
        offset = data.body(block.body).xpos[:2] - data.site(self.ee.ee_site).xpos[:2]
        target = self._way(self.env.task_obj.blocks.index(block))[1][:2] - offset
        carry_z = TABLE_HEIGHT + self.ee.grasp_depth + 0.13
        self.move(np.array([*target, carry_z]) + self.jitter())
        self.move([*target, carry_z - 0.05], speed=0.15)
        self.grip(0.0, steps=8)
        self.move([*target, carry_z], speed=0.2)
        if self._todo:  # (after the last block, the expert sends the arm home anyway)
            block_pos, container = self._way(self._todo[0])
            if self._best_side(block_pos[1], container[1])[1] != self.side:
                self.move(*self._home[self.side])
        return True


class R1LiteScoopExpert(BodyRidingExpert, ScoopExpert):
    """Scoop with the right arm: drive up to the table, shifted a little toward the ledge; for each pour, shift the
    base toward the bin (the lifted scoop rides along), pour, and shift back."""

    WORK_Y = -0.05  # world y of the base while grasping, scooping and returning the scoop
    POUR_Y = -0.06  # y of the base relative to the bin's while pouring
    TUNING = ScoopTuning(tip_back=-0.6)  # the handle turns a little in the gripper under the load: aim further back

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._stance_x = STANCE_X + rng.uniform(-0.02, 0.0)
        self._arrived = False

    def _stand(self, y: float) -> None:
        self._body_key(self._stance_x, y + self.rng.uniform(-0.02, 0.02), self.rng.uniform(-0.04, 0.04))

    def plan(self) -> bool:
        if not self._arrived:
            self._arrived = True
            self._stand(self.WORK_Y)
            return True
        return super().plan()

    def _before_pour(self, bin_pos: np.ndarray) -> None:
        """The base shifts toward the bin for the pour ..."""
        self._stand(bin_pos[1] + self.POUR_Y)

    def _after_pour(self) -> None:
        """... and back to its work stance after it."""
        self._stand(self.WORK_Y)


# The expert of each task, by task name (registered in lerobot_egox.envs.registration).
EXPERTS = {
    "sort": R1LiteSortExpert,
    "scoop": R1LiteScoopExpert,
}
