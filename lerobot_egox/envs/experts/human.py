"""The human's experts: Sort and Scoop as a person does them, with head motion.

Before a hand sets off toward a place away from where the person looks, the head turns and leans toward it (the
gaze leads the hand, as in people), each head pose with a small random sway. Sort is bimanual (the hand on the
side of the block's way moves it, :meth:`SortExpert.side_for`); the right hand scoops.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs import scoop
from lerobot_egox.envs.experts.base import BODY, SPEED, Expert, yaw_of
from lerobot_egox.envs.experts.scoop import DRAG_SPEED, ScoopExpert, ScoopTuning, ToolScoopExpert
from lerobot_egox.envs.experts.sort import SortExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.robots import human

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

GAZE_SHIFT = 0.1  # m: a hand key pose this far (horizontally) from the gaze point draws the gaze there first
YAW_GAIN = 0.7  # the head turns this fraction of the way toward the gaze point (the eyes do the rest) ...
LEAN = 0.2  # ... and shifts this fraction of the gaze point's offset from the work centre
SWAY = (0.008, 0.03)  # m, rad: uniform random sway of each head key pose (position, yaw)
IDLE_LEFT_HAND = np.array([0.2, 0.4, TABLE_HEIGHT + 0.1])  # palm centre of the left hand while the right scoops
TRANSIT_SPEED = 0.45  # m/s of a hand moving between places (the experts' default is 0.3)
SCOOP_TRANSIT_GAIN = 1.4
BACK_CLEARANCE = 0.003  # m: the back edge of a tipped-back dish above the box floor
HAND_BELOW_PALM = 0.06  # m: how far the fingers of a hand holding the scoop reach below its palm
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
        """Queue a hand key pose (after a gaze shift toward it if it is far from the gaze point); transit moves
        (those at the default speed) go at a person's :data:`TRANSIT_SPEED`."""
        target = np.asarray(pos, dtype=float)
        if np.linalg.norm(target[:2] - self._gaze) > GAZE_SHIFT:
            self.look_at(target[:2])
        super().move(target, rot, grip, TRANSIT_SPEED if speed == SPEED else speed)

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

    TUNING = ScoopTuning(
        extra_lanes=ToolScoopExpert.TUNING.extra_lanes,  # extra passes along the fullest lane
        enough_skips_passes=True,
        drag_clearance=-0.003,
        tip_back=-0.65,
        tip_speed=DRAG_SPEED,
        extra_pass_before=280,  # a human pass is short enough to fit an extra pass started this late
    )

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = "right") -> None:
        super().__init__(env, rng, side)
        self._left_parked = False

    def _move_scoop(self, pos, pitch: float, speed: float = SPEED) -> None:
        """As :meth:`ScoopExpert._move_scoop`, with two changes. The scoop is raised where needed so that the
        hand's fingers (which hang below the handle) stay above the litter box's walls and the dish's back edge
        above the box floor: tipping the dish back in the box would otherwise press the hand or the dish against
        the box and turn the scoop in the fingertip grasp. Every scoop move but the drag and the tip-back (at
        :data:`DRAG_SPEED`) is sped up by :data:`SCOOP_TRANSIT_GAIN`."""
        pos = np.array(pos, dtype=float)
        box = self.env.task_obj.box_pos(self.env.model, self.env.data)
        floor, top = box[2] + scoop.BOX_WALL, box[2] + scoop.BOX_HEIGHT
        pos[2] = max(pos[2], floor + scoop.DISH[0] * np.sin(-pitch) + BACK_CLEARANCE)
        palm = geometry.se3(geometry.rot_y(pitch), pos) @ self._scoop_from_palm
        pos[2] += max(0.0, top + HAND_BELOW_PALM - palm[2, 3])
        super()._move_scoop(pos, pitch, speed * SCOOP_TRANSIT_GAIN if speed > DRAG_SPEED else speed)

    def plan(self) -> bool:
        if not self._left_parked:
            self._left_parked = True
            self.use("left")
            self.move(IDLE_LEFT_HAND + self.jitter(0.01), speed=0.6)
            self.use("right")
            return True
        return super().plan()


# The expert of each task, by task name (registered in lerobot_egox.envs.registration).
EXPERTS = {
    "sort": HumanSortExpert,
    "scoop": HumanScoopExpert,
}
