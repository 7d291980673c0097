"""Scripted experts: solve Sort and Scoop from privileged object states, acting only through EgoX actions.

An expert plans key poses of the end effector in the world (position, yaw about the vertical, grip in [0, 1])
from the current object states, interpolates between them with randomised timing and small random offsets, and
emits each step's target as an EgoX action (EE pose in the current F_u, EE link keypoints from the embodiment's
open and closed postures), which the env's controller executes like any policy's action.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.robot import TABLE_HEIGHT

SPEED = 0.3  # m/s of the end effector between key poses
PALM_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # hand x forward, palm facing down


@dataclass
class KeyPose:
    """A world-frame end-effector key pose reached after ``steps`` control steps."""

    pos: np.ndarray
    yaw: float
    grip: float
    steps: int
    roll: float = 0.0


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def face_yaw(yaw: float) -> float:
    """The yaw in [-pi/4, pi/4] aligned with a face normal of a square object at ``yaw``."""
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


class Expert:
    """Base scripted expert for one end effector of an env's robot."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str = "right") -> None:
        self.env = env
        self.rng = rng
        self.ee = env.robot.effector(side)
        ctrl = env.controller
        self._open = ctrl.keypoints(self.ee, np.array(self.ee.open_posture))
        self._closed = ctrl.keypoints(self.ee, np.array(self.ee.closed_posture))
        world_ee = env.world_from_site(self.ee.ee_site)
        self._pos = world_ee[:3, 3].copy()
        self._yaw = 0.0
        self._grip = 0.0
        self._roll = 0.0
        self._home = self._pos.copy()
        self._queue: deque[KeyPose] = deque()
        self._segment: list[tuple[np.ndarray, float, float, float]] = []
        self.done = False

    # ---- planning helpers ------------------------------------------------------------------------------
    def move(self, pos, yaw: float | None = None, grip: float | None = None, roll: float | None = None, speed=SPEED):
        """Queue a key pose, timed from the distance at a randomised speed (at least 2 steps)."""
        last = self._queue[-1] if self._queue else KeyPose(self._pos, self._yaw, self._grip, 0, self._roll)
        pos = np.asarray(pos, dtype=float)
        yaw = last.yaw if yaw is None else yaw
        grip = last.grip if grip is None else grip
        roll = last.roll if roll is None else roll
        dist = np.linalg.norm(pos - last.pos) + 0.08 * abs(yaw - last.yaw) + 0.08 * abs(roll - last.roll)
        steps = max(2, int(np.ceil(dist / (speed * self.rng.uniform(0.75, 1.25)) * layout.FPS)))
        self._queue.append(KeyPose(pos, yaw, grip, steps, roll))

    def grip(self, value: float, steps: int = 8) -> None:
        last = self._queue[-1] if self._queue else KeyPose(self._pos, self._yaw, self._grip, 0, self._roll)
        self._queue.append(KeyPose(last.pos, last.yaw, value, steps + int(self.rng.integers(0, 3)), last.roll))

    def jitter(self, scale: float = 0.003) -> np.ndarray:
        return self.rng.uniform(-scale, scale, size=3) * np.array([1.0, 1.0, 0.3])

    def plan(self) -> bool:
        """Queue the next phase from the current object states; False when the task is finished."""
        raise NotImplementedError

    # ---- acting ----------------------------------------------------------------------------------------
    def act(self) -> np.ndarray:
        """The next EgoX action."""
        if not self._segment:
            if not self._queue and not self.done and not self.plan():
                self.done = True
                self.move(self._home, 0.0, 0.0, 0.0)
            if self._queue:
                key = self._queue.popleft()
                start = (self._pos, self._yaw, self._grip, self._roll)
                for k in range(1, key.steps + 1):
                    a = k / key.steps
                    a = a * a * (3 - 2 * a)  # smooth start and stop
                    self._segment.append(
                        (
                            start[0] + (key.pos - start[0]) * a,
                            start[1] + (key.yaw - start[1]) * a,
                            start[2] + (key.grip - start[2]) * a,
                            start[3] + (key.roll - start[3]) * a,
                        )
                    )
        if self._segment:
            self._pos, self._yaw, self._grip, self._roll = self._segment.pop(0)
        return self.action(self._pos, self._yaw, self._grip, self._roll)

    def action(self, pos: np.ndarray, yaw: float, grip: float, roll: float = 0.0) -> np.ndarray:
        """The EgoX action for a world EE target and a grip level."""
        world_target = geometry.se3(rot_z(yaw) @ rot_x(roll) @ PALM_DOWN, pos)
        fu_target = geometry.se3_inverse(self.env.world_from_fu()) @ world_target
        action = np.zeros(layout.ACTION.size, dtype=np.float32)
        off = layout.ACTION.offsets
        action[off[f"{self.ee.side}_ee_pose"]] = geometry.pose9_from_transform(fu_target)
        keypoints = (1 - grip) * self._open + grip * self._closed
        start = off[f"{self.ee.side}_ee_keypoints"].start
        action[start : start + keypoints.size] = keypoints.reshape(-1)
        return action * self.env.robot.spec.action_mask


class SortExpert(Expert):
    """Pick each block top-down, carry it over its container, release it; one block per phase."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str = "right") -> None:
        super().__init__(env, rng, side)
        self._todo = list(rng.permutation(len(env.task_obj.blocks)))
        self._holding = None

    def plan(self) -> bool:
        task = self.env.task_obj
        data, model = self.env.data, self.env.model
        depth = self.ee.grasp_depth
        carry_z = TABLE_HEIGHT + depth + 0.13
        if self._holding is not None:
            # Place: put the block itself (wherever it sits in the hand) over the container centre.
            block, self._holding = self._holding, None
            offset = data.body(block.body).xpos[:2] - data.site(self.ee.ee_site).xpos[:2]
            target = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]][:2] - offset
            self.move(np.array([*target, carry_z]) + self.jitter(), self._yaw)
            self.move([*target, carry_z - 0.05], speed=0.15)
            self.grip(0.0, steps=8)
            self.move([*target, carry_z], speed=0.2)
            return True
        if not self._todo:
            return False
        block = task.blocks[self._todo.pop(0)]
        pos = data.body(block.body).xpos.copy()
        xmat = data.body(block.body).xmat
        yaw = face_yaw(float(np.arctan2(xmat[3], xmat[0])))
        grasp_z = max(pos[2] + depth, TABLE_HEIGHT + depth + 0.027)
        self.move(np.array([*pos[:2], carry_z]) + self.jitter(), yaw, 0.0)
        self.move(np.array([*pos[:2], grasp_z]) + self.jitter(0.002), yaw, speed=0.2)
        self.grip(1.0, steps=10)
        self.move([*pos[:2], carry_z], yaw, speed=0.2)
        self._holding = block
        return True


EXPERTS = {"sort": SortExpert}


def make_expert(env: EgoXEnv, rng: np.random.Generator) -> Expert:
    """The scripted expert for an env's task (after ``env.reset``)."""
    return EXPERTS[env.task](env, rng)
