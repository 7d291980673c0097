"""The Sort expert: pick each block top-down, carry it over its container, release it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox.envs.experts.base import PRE_GRASP, SWEEP, Expert, face_yaw, yaw_of
from lerobot_egox.envs.robot import TABLE_HEIGHT

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

HELD_HEIGHT = 0.05  # a block lifted less than this above its resting height after the lift was not grasped
MAX_RETRIES = 2  # grasp attempts per block after the first


class SortExpert(Expert):
    """Pick each block top-down, carry it over its container, release it; one block per phase; a missed grasp
    is tried again (:data:`MAX_RETRIES` times) from where the block lies then. A bimanual robot
    moves each block with the hand on the side of the block's way (:meth:`side_for`) and sends that hand home
    after the release, out of the other hand's way."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._todo = list(rng.permutation(len(env.task_obj.blocks)))
        self._holding = None
        self._retries: dict[int, int] = {}

    @staticmethod
    def first_clear_yaw(xy: np.ndarray, candidates, others: list[np.ndarray]) -> float:
        """The first of the ``candidates`` yaws whose closing sweep (along the hand's x) at ``xy`` misses every point
        of ``others``; the first candidate if none does."""
        for candidate in candidates:
            axis = np.array([np.cos(candidate), np.sin(candidate)])
            clear = all(abs((o - xy) @ axis) > SWEEP[0] or abs(np.cross(axis, o - xy)) > SWEEP[1] for o in others)
            if clear:
                return float(candidate)
        return float(candidates[0])

    @staticmethod
    def grasp_yaw(xy: np.ndarray, yaw: float, others: list[np.ndarray]) -> float:
        """Of the four face-aligned yaws, the smallest whose closing sweep misses the other blocks."""
        candidates = sorted((yaw + k * np.pi / 2 for k in (-2, -1, 0, 1)), key=abs)
        return SortExpert.first_clear_yaw(xy, candidates, others)

    def side_for(self, block_xy: np.ndarray, container_xy: np.ndarray) -> str:
        """The end effector that moves a block: the one whose home is nearest the middle of the block's way."""
        middle = (block_xy + container_xy) / 2
        effectors = self.env.robot.end_effectors
        return min(effectors, key=lambda ee: np.linalg.norm(self._home[ee.side][0][:2] - middle)).side

    def plan(self) -> bool:
        task = self.env.task_obj
        data, model = self.env.data, self.env.model
        depth = self.ee.grasp_depth
        carry_z = TABLE_HEIGHT + depth + 0.13
        if self._holding is not None:
            block, self._holding = self._holding, None
            if data.body(block.body).xpos[2] < TABLE_HEIGHT + block.half + HELD_HEIGHT:
                # The grasp missed: open, and pick the block again from where it is now (a few times at most).
                index = task.blocks.index(block)
                self._retries[index] = self._retries.get(index, 0) + 1
                if self._retries[index] <= MAX_RETRIES:
                    self._todo.insert(0, index)
                self.grip(0.0, steps=6)
                return True
            # Place: put the block itself (wherever it sits in the hand) over the container centre.
            offset = data.body(block.body).xpos[:2] - data.site(self.ee.ee_site).xpos[:2]
            target = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]][:2] - offset
            self.move(np.array([*target, carry_z]) + self.jitter())
            self.move([*target, carry_z - 0.05], speed=0.15)
            self.grip(0.0, steps=8)
            self.move([*target, carry_z], speed=0.2)
            if len(self.env.robot.end_effectors) > 1:
                self.move(*self._home[self.side])
            return True
        if not self._todo:
            return False
        block = task.blocks[self._todo.pop(0)]
        pos = data.body(block.body).xpos.copy()
        container = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]][:2]
        self.use(self.side_for(pos[:2], container))
        depth = self.ee.grasp_depth
        carry_z = TABLE_HEIGHT + depth + 0.13
        others = [data.body(b.body).xpos[:2] for b in task.blocks if b is not block]
        yaw = self.grasp_yaw(pos[:2], face_yaw(yaw_of(data.body(block.body).xmat.reshape(3, 3))), others)
        grasp_z = max(pos[2] + depth, TABLE_HEIGHT + depth + 0.017)
        self.move(np.array([*pos[:2], carry_z]) + self.jitter(), self.palm_down(yaw), PRE_GRASP)
        self.move(np.array([*pos[:2], grasp_z]) + self.jitter(0.002), speed=0.2)
        self.grip(1.0, steps=10)
        self.move([*pos[:2], carry_z], speed=0.2)
        self._holding = block
        return True
