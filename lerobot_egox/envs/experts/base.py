"""The scripted-expert machinery: key poses of end effectors and of the body, interpolated into EgoX actions.

An expert plans world-frame key poses (position, rotation, grip in [0, 1]) for one end effector at a time, and
for embodiments with a body-pose action also key poses of the body (the world pose of F_u), from the current
object states. It interpolates between them with randomised timing and small random offsets and emits each
step's targets as an EgoX action (body pose relative to F_u at the episode start, EE poses in the current F_u,
EE link keypoints blended from the embodiment's open and closed postures), which the env's controller executes
like any policy's action. End effectors that are not moving hold their last target.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox import geometry, layout

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

SPEED = 0.3  # m/s of the end effector between key poses
UP = np.array([0.0, 0.0, 1.0])
PRE_GRASP = 0.35  # grip level while approaching an object: fingers half closed, clear of neighbours
SWEEP = (0.13, 0.075)  # half extents (along, across) of the area the closing hand sweeps, metres
SCOOP_MARGIN = 1.3  # the Scoop expert aims for this multiple of the task's success fraction in the bin
# EE frame convention (robot.EndEffector): z the approach direction, x the closing direction.
PALM_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # x forward, approach down
BODY = "body"  # the key-pose "side" of body targets


@dataclass
class KeyPose:
    """A world-frame key pose (position, rotation) and grip of one end effector (``side``) or of the body
    (``side == "body"``: the world pose of F_u), reached after ``steps`` control steps."""

    pos: np.ndarray
    rot: np.ndarray
    grip: float
    steps: int
    side: str


def face_yaw(yaw: float) -> float:
    """The yaw in [-pi/4, pi/4] aligned with a face normal of a square object at ``yaw``."""
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def yaw_of(rotation: np.ndarray) -> float:
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


class Expert:
    """Base scripted expert for an env's robot; ``side`` is the end effector that moves first."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        self.env = env
        self.rng = rng
        ctrl = env.controller
        self._postures: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._current: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
        for ee in env.robot.end_effectors:
            if ee.ee_joints:
                opened = ctrl.keypoints(ee, np.array(ee.open_posture))
                closed = ctrl.keypoints(ee, np.array(ee.closed_posture))
                self._postures[ee.side] = (opened, closed)
            world_ee = env.world_from_site(ee.ee_site)
            self._current[ee.side] = (world_ee[:3, 3].copy(), world_ee[:3, :3].copy(), 0.0)
        self.has_body = bool(env.robot.body_frame) and env.robot.spec.body_pose_action
        if self.has_body:
            world_fu = env.world_from_fu()
            self._current[BODY] = (world_fu[:3, 3].copy(), world_fu[:3, :3].copy(), 0.0)
        self._home = {side: (pose[0].copy(), pose[1].copy()) for side, pose in self._current.items()}
        self.side = side or env.robot.end_effectors[-1].side
        self._queue: deque[KeyPose] = deque()
        self._segment: list[tuple[str, np.ndarray, np.ndarray, float]] = []
        self.done = False
        self.steps = 0

    @property
    def ee(self):
        """The end effector the next key poses move."""
        return self.env.robot.effector(self.side)

    def use(self, side: str) -> None:
        """Move ``side``'s end effector with the next key poses."""
        self.env.robot.effector(side)  # a clear error for a side the robot lacks
        self.side = side

    # ---- planning helpers ------------------------------------------------------------------------------
    def _last(self, side: str | None = None) -> KeyPose:
        side = side or self.side
        for key in reversed(self._queue):
            if key.side == side:
                return key
        pos, rot, grip = self._current[side]
        return KeyPose(pos, rot, grip, 0, side)

    def _steps(self, last: KeyPose, pos: np.ndarray, rot: np.ndarray, speed: float) -> int:
        angle = np.arccos(np.clip((np.trace(last.rot.T @ rot) - 1) / 2, -1.0, 1.0))
        dist = np.linalg.norm(pos - last.pos) + 0.1 * angle
        return max(2, int(np.ceil(dist / (speed * self.rng.uniform(0.75, 1.25)) * layout.FPS)))

    def move(self, pos, rot: np.ndarray | None = None, grip: float | None = None, speed: float = SPEED) -> None:
        """Queue a key pose of the active end effector, timed from the distance (and rotation) at a randomised
        speed (at least 2 steps)."""
        last = self._last()
        pos = np.asarray(pos, dtype=float)
        rot = last.rot if rot is None else rot
        grip = last.grip if grip is None else grip
        self._queue.append(KeyPose(pos, rot, grip, self._steps(last, pos, rot, speed), self.side))

    def move_body(self, pos, yaw: float, speed: float = 0.15) -> None:
        """Queue a body key pose: F_u at world ``pos`` turned ``yaw`` about the vertical."""
        if not self.has_body:
            raise ValueError(f"{self.env.robot.spec.name} has no body-pose action")
        last = self._last(BODY)
        pos, rot = np.asarray(pos, dtype=float), geometry.rot_z(yaw)
        self._queue.append(KeyPose(pos, rot, 0.0, self._steps(last, pos, rot, speed), BODY))

    def grip(self, value: float, steps: int = 8) -> None:
        last = self._last()
        self._queue.append(KeyPose(last.pos, last.rot, value, steps + int(self.rng.integers(0, 3)), self.side))

    def jitter(self, scale: float = 0.003) -> np.ndarray:
        return self.rng.uniform(-scale, scale, size=3) * np.array([1.0, 1.0, 0.3])

    def plan(self) -> bool:
        """Queue the next phase from the current object states; False when the task is finished."""
        raise NotImplementedError

    # ---- acting ----------------------------------------------------------------------------------------
    def act(self) -> np.ndarray:
        """The next EgoX action."""
        self.steps += 1
        if not self._segment:
            if not self._queue and not self.done and not self.plan():
                self.done = True
                self.move(*self._home[self.side], grip=0.0)
            if self._queue:
                key = self._queue.popleft()
                pos0, rot0, grip0 = self._current[key.side]
                for k in range(1, key.steps + 1):
                    a = k / key.steps
                    a = a * a * (3 - 2 * a)  # smooth start and stop
                    self._segment.append(
                        (
                            key.side,
                            pos0 + (key.pos - pos0) * a,
                            geometry.slerp(rot0, key.rot, a),
                            grip0 + (key.grip - grip0) * a,
                        )
                    )
        if self._segment:
            side, pos, rot, grip = self._segment.pop(0)
            self._current[side] = (pos, rot, grip)
        return self.action()

    def action(self) -> np.ndarray:
        """The EgoX action for the current targets of the body and of every end effector."""
        action = np.zeros(layout.ACTION.size, dtype=np.float32)
        off = layout.ACTION.offsets
        if self.has_body:
            pos, rot, _ = self._current[BODY]
            fu0_from_world = geometry.se3_inverse(self.env.world_from_fu0)
            action[off["body_pose"]] = geometry.pose9_from_transform(fu0_from_world @ geometry.se3(rot, pos))
        fu_from_world = geometry.se3_inverse(self.env.world_from_fu())
        for ee in self.env.robot.end_effectors:
            pos, rot, grip = self._current[ee.side]
            action[off[f"{ee.side}_ee_pose"]] = geometry.pose9_from_transform(fu_from_world @ geometry.se3(rot, pos))
            if ee.side in self._postures:
                opened, closed = self._postures[ee.side]
                keypoints = (1 - grip) * opened + grip * closed
                start = off[f"{ee.side}_ee_keypoints"].start
                action[start : start + keypoints.size] = keypoints.reshape(-1)
        return action * self.env.robot.spec.action_mask

    def palm_down(self, yaw: float) -> np.ndarray:
        return geometry.rot_z(yaw) @ PALM_DOWN
