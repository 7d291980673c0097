"""The human's experts: Sort and Scoop as a person does them, with head motion.

Before a hand sets off toward a place away from where the person looks, the head turns and leans toward it (the
gaze leads the hand, as in people), each head pose with a small random sway. Sort is bimanual (the hand on the
side of the block's way moves it, :meth:`SortExpert.side_for`); the right hand scoops.
"""

from __future__ import annotations

import numpy as np

from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts.base import BODY, SCOOP_MARGIN, SPEED, Expert, yaw_of
from lerobot_egox.envs.experts.scoop import ScoopExpert
from lerobot_egox.envs.experts.sort import SortExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.robots import human

GAZE_SHIFT = 0.1  # m: a hand key pose this far (horizontally) from the gaze point draws the gaze there first
YAW_GAIN = 0.7  # the head turns this fraction of the way toward the gaze point (the eyes do the rest) ...
LEAN = 0.2  # ... and shifts this fraction of the gaze point's offset from the work centre
SWAY = (0.008, 0.03)  # m, rad: uniform random sway of each head key pose (position, yaw)
IDLE_LEFT_HAND = np.array([0.2, 0.4, TABLE_HEIGHT + 0.1])  # palm centre of the left hand while the right scoops
HEAD_SPEED = 0.4  # m/s (plus 0.1 m per rad) of the head between its key poses
# Where the head camera looks at the start: the work centre on the table.
WORK_CENTRE = np.array([human.EYES[0] + (human.EYES[2] - TABLE_HEIGHT) / np.tan(human.GAZE_PITCH), human.EYES[1]])


class GazeMixin(Expert):
    """Head motion for a human expert: :meth:`move` first turns the gaze toward a far hand target."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        pos, rot, _ = self._current[BODY]
        self._head0, self._yaw0 = pos.copy(), yaw_of(rot)
        self._gaze = WORK_CENTRE.copy()

    def move(self, pos, rot: np.ndarray | None = None, grip: float | None = None, speed: float = SPEED) -> None:
        target = np.asarray(pos, dtype=float)
        if np.linalg.norm(target[:2] - self._gaze) > GAZE_SHIFT:
            self.look_at(target[:2])
        super().move(target, rot, grip, speed)

    def look_at(self, point: np.ndarray) -> None:
        """Queue a head key pose turned and leaned toward the table point ``point`` (x, y), with sway."""
        self._gaze = np.asarray(point, dtype=float).copy()
        offset = self._gaze - self._head0[:2]
        yaw = self._yaw0 + YAW_GAIN * (np.arctan2(offset[1], offset[0]) - self._yaw0)
        lean = np.array([*(LEAN * (self._gaze - WORK_CENTRE)), 0.0])
        sway = self.rng.uniform(-SWAY[0], SWAY[0], size=3)
        self.move_body(self._head0 + lean + sway, yaw + self.rng.uniform(-SWAY[1], SWAY[1]), speed=HEAD_SPEED)


class HumanSortExpert(GazeMixin, SortExpert):
    """Bimanual Sort with head motion."""


class HumanScoopExpert(GazeMixin, ScoopExpert):
    """Scoop with the right hand, with head motion; first the idle left hand is put down out of the way, and
    like a person it stops scooping once the bin holds enough (privileged particle count). A
    fingertip grasp lets the dish turn a little in the hand, so the lip is planned slightly into the floor while
    dragging (the hand then presses it down with bounded force), and the dish is tipped back further
    at the far wall (it sags back about 0.1 rad in the hand while lifting its catch)."""

    DRAG_CLEARANCE = -0.003
    TIP_BACK = (-0.65, 0.1)

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = "right") -> None:
        super().__init__(env, rng, side)
        self._left_parked = False

    def plan(self) -> bool:
        if not self._left_parked:
            self._left_parked = True
            self.use("left")
            self.move(IDLE_LEFT_HAND + self.jitter(0.01), speed=0.6)
            self.use("right")
            return True
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        if self._phase == "scoop" and task.in_bin(model, data).mean() >= SCOOP_MARGIN * task.success_fraction:
            self._phase = "return"  # enough in the bin already: the remaining planned passes are skipped
        return super().plan()


def make_expert(env: EgoXEnv, rng: np.random.Generator) -> Expert:
    """The human expert of the env's task."""
    if env.task == "scoop":
        return HumanScoopExpert(env, rng)
    return HumanSortExpert(env, rng)
