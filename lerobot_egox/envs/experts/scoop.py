"""The Scoop experts: with a grasped scoop (hands, grippers) and with a robot whose tool is the scoop (Z1).

One script (:meth:`ScoopExpert.script`) for every embodiment: grasp the handle, scoop along the planned lanes, scoop
again while the bin holds too little, set the scoop back on the ledge and let go. Embodiments differ in the numbers
of a :class:`ScoopTuning` and, where their body moves with the hand, in the hooks that reach a pose
(:meth:`ScoopExpert.approach_handle`, :meth:`ScoopExpert.enter_lane`, :meth:`ScoopExpert.over_bin`,
:meth:`ScoopExpert.return_scoop`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs import scoop
from lerobot_egox.envs.dish import DISH
from lerobot_egox.envs.experts.base import SCOOP_MARGIN, SPEED, UP, Expert, yaw_of

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

# Moves of a pass, shared by every embodiment (metres, radians, m/s).
LIP_PITCH_JITTER = 0.03  # rad, uniform, of the drag pitch
LANE_JITTER = 0.005  # m, uniform, of a pass's lateral offset
RANDOM_LANE = 0.035  # m: without candidate lanes, an extra pass's lane is uniform within +- this
START_GAP = 0.008  # m between the dish's back and the near wall at the start of the drag
ENTRY_HEIGHT = 0.05  # m above the box rim where the dish comes in over the near wall ...
ENTRY_SPEED = 0.25  # ... at this speed
LOWER_SPEED = 0.12  # m/s of the dish going down into the litter
DRAG_SPEED = 0.1  # m/s of the drag through the litter
LIFT_BACK, LIFT_HEIGHT, LIFT_SPEED = 0.02, 0.1, 0.2  # m back from the drag's end, m above the rim, m/s
CARRY_PITCH = -0.4  # rad, tipped back while carried to the bin
POUR_BEHIND = 0.03  # m: the scoop frame this far behind the bin's centre while pouring
POUR_PITCH, POUR_JITTER, POUR_SPEED = 0.9, 0.1, 0.2  # rad front down (uniform jitter) to pour, m/s
POUR_RISE, POURED_PITCH = 0.02, -0.2  # m up and rad back after the pour
RETURN_HEIGHT, RETURN_SPEED = 0.06, 0.25  # m above the ledge rest pose, m/s, on the way back ...
SET_DOWN_HEIGHT, SET_DOWN_SPEED = 0.005, 0.1  # ... and where it is set down
HANDLE_GRASP_SPEED, HANDLE_LIFT, HANDLE_LIFT_SPEED = 0.2, 0.07, 0.15  # down to the handle; lifted this much, m/s
RELEASE_STEPS, RELEASE_LIFT, RELEASE_SPEED = 8, 0.08, 0.15  # the hand opens, then rises this much (m) at m/s
TOOL_HOLD_STEPS = 30  # a tool has no grip: it holds its pose on the ledge in rounds of this many steps
TOOL_LIFT_SPEED = 0.15  # m/s of a tool lifting off the ledge for another pass


@dataclass(frozen=True)
class ScoopTuning:
    """The numbers by which the Scoop experts of the embodiments differ (metres, radians, m/s, control steps)."""

    lanes: tuple[float, ...] = (-0.03, 0.03)  # lateral offsets of the planned passes from the box centre line
    extra_lanes: tuple[float, float, int] | None = None  # (first, last, count) candidates for extra passes, of
    # which the fullest is taken (:func:`fullest_lane`); None: a random lane
    later_passes_fullest: bool = False  # planned passes after the first go along the fullest lane too
    enough_skips_passes: bool = False  # the planned passes stop once the bin holds SCOOP_MARGIN x the target
    measure_each_pass: bool = False  # the hand-to-scoop transform is measured again before every pass
    handle_depth: float | None = None  # palm above the handle's centre line (None: the end effector's grasp depth)
    handle_approach: float = 0.08  # the hand first comes this far above its grasp pose
    lip_pitch: float = 0.12  # rad, the dish's front down while dragging
    drag_clearance: float = 0.002  # planned height of the dish's lip above the box floor while dragging
    drag_end_gap: float = 0.012  # the level dish's front this far short of the far wall at the drag's end
    tip_back: float = -0.4  # rad the dish is tipped back to at the far wall ...
    tip_speed: float = 0.1  # ... at this speed ...
    tip_rise: float = 0.01  # ... rising this much
    pour_height: float = 0.07  # the scoop frame above the bin's rim while pouring
    transit_gain: float = 1.0  # speed-up of the moves over the box rim and at the bin
    extra_pass_before: int = 250  # steps: later than this, no extra pass for SCOOP_MARGIN is started
    last_pass_before: int = 0  # steps: before this, an extra pass is started while short of the target itself


def fullest_lane(expert: Expert, first: float, last: float, count: int) -> float:
    """Of ``count`` lanes from ``first`` to ``last`` (lateral offsets from the box centre line), the one whose
    dish-wide strip holds the most particles still in the box (privileged positions), with a random pick among
    equally full lanes."""
    task, model, data = expert.env.task_obj, expert.env.model, expert.env.data
    rel = task.particle_positions(data) - task.box_pos(model, data)
    in_box = (np.abs(rel[:, 0]) < scoop.BOX_INNER[0]) & (np.abs(rel[:, 1]) < scoop.BOX_INNER[1])
    in_box &= rel[:, 2] < scoop.BOX_HEIGHT
    lanes = np.linspace(first, last, count)
    counts = np.array([(in_box & (np.abs(rel[:, 1] - lane) < DISH[1] - LANE_JITTER)).sum() for lane in lanes])
    return float(expert.rng.choice(lanes[counts == counts.max()]))


class ScoopExpert(Expert):
    """Grasp the scoop's handle, drag the tilted dish through the litter, lift it tipped back, dump it over the bin,
    and set the scoop back on the ledge. Scoop poses are planned for the scoop and mapped to the hand through the
    hand-to-scoop transform measured after the grasp."""

    TUNING = ScoopTuning()

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._script = self.script()

    def plan(self) -> bool:
        return next(self._script, False)

    # ---- the script ----------------------------------------------------------------------------------------
    def script(self) -> Iterator[bool]:
        """The key poses of the whole task; each ``yield`` ends one plan (its key poses queued)."""
        tuning = self.TUNING
        yield from self.grasp_handle()
        self._measure_grasp()
        lanes = list(self.rng.permutation(tuning.lanes))
        self._scoop_pass(lanes.pop(0))
        yield True
        while lanes:
            if tuning.enough_skips_passes and self.in_bin() >= SCOOP_MARGIN * self.env.task_obj.success_fraction:
                break  # enough in the bin already: the remaining planned passes are skipped
            if tuning.later_passes_fullest:
                lanes = [self._extra_lane() for _ in lanes]
            self._scoop_pass(lanes.pop(0))
            yield True
        yield from self.finish()

    def grasp_handle(self) -> Iterator[bool]:
        """Come down on the handle from above (fingers along it), close the hand, lift the scoop."""
        depth = self.ee.grasp_depth if self.TUNING.handle_depth is None else self.TUNING.handle_depth
        scoop_pose = self._scoop()
        handle = geometry.transform_points(scoop_pose, np.array([[scoop.GRIP_X, 0.0, scoop.GRIP_Z]]))[0]
        rot = self.palm_down(yaw_of(scoop_pose[:3, :3]) + np.pi / 2)
        self.approach_handle(handle, handle + UP * (depth + self.TUNING.handle_approach) + self.jitter(), rot)
        self.move(handle + UP * depth + self.jitter(0.002), speed=HANDLE_GRASP_SPEED)
        self.grip(1.0, steps=10)
        self.move(handle + UP * (depth + HANDLE_LIFT), speed=HANDLE_LIFT_SPEED)
        yield True

    def finish(self) -> Iterator[bool]:
        """Extra passes while the bin holds too little, then the scoop back on the ledge and let go."""
        tuning, task = self.TUNING, self.env.task_obj
        while (self.steps < tuning.extra_pass_before and self.in_bin() < SCOOP_MARGIN * task.success_fraction) or (
            self.steps < tuning.last_pass_before and self.in_bin() < task.success_fraction
        ):
            self._scoop_pass(self._extra_lane())
            yield True
        rest = task.rest_pose(self.env.model, self.env.data)
        self.return_scoop(rest + UP * RETURN_HEIGHT)
        yield True
        self._measure_grasp()  # the scoop may have shifted in the hand while pouring
        self._move_scoop(rest + UP * SET_DOWN_HEIGHT, 0.0, speed=SET_DOWN_SPEED)
        yield True
        yield from self.let_go()

    def let_go(self) -> Iterator[bool]:
        """Open the hand and lift it clear of the scoop."""
        self.grip(0.0, steps=RELEASE_STEPS)
        self.move(self._last().pos + UP * RELEASE_LIFT, speed=RELEASE_SPEED)
        yield True

    # ---- hooks: how the end effector reaches a pose (an embodiment whose body moves along overrides them) ---
    def approach_handle(self, handle: np.ndarray, above: np.ndarray, rot: np.ndarray) -> None:
        """Bring the open hand to ``above`` the handle centre ``handle``, turned ``rot``."""
        self.move(above, rot, 0.0)

    def enter_lane(self, pos, pitch: float) -> None:
        """Bring the scoop over the near wall at the start of a lane."""
        self._move_scoop(pos, pitch, speed=ENTRY_SPEED * self.TUNING.transit_gain)

    def over_bin(self, over) -> float:
        """Carry the scoop (tipped back) over the bin; returns the pitch to pour at."""
        self._move_scoop(over, CARRY_PITCH, speed=ENTRY_SPEED * self.TUNING.transit_gain)
        return POUR_PITCH + self.rng.uniform(-POUR_JITTER, POUR_JITTER)

    def return_scoop(self, pos) -> None:
        """Carry the scoop, level, back above its rest pose on the ledge."""
        self._move_scoop(pos, 0.0, speed=RETURN_SPEED)

    def _before_pour(self, bin_pos: np.ndarray) -> None:
        """Called in each pass after the lift, before the dish moves over the bin (a mobile robot shifts here)."""

    def _after_pour(self) -> None:
        """Called at the end of each pass, after the pour."""

    # ---- one pass --------------------------------------------------------------------------------------------
    def _scoop_pass(self, lane: float) -> None:
        """One pass: lower the front-down dish at the near wall, drag it to the far wall, tip it back, lift it,
        tip it out over the bin."""
        tuning = self.TUNING
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        if tuning.measure_each_pass:
            self._measure_grasp()  # the scoop may have turned in the hand during the last pass
        box = task.box_pos(model, data)
        floor = box[2] + scoop.BOX_WALL
        dx = DISH[0]
        lip_pitch = tuning.lip_pitch + self.rng.uniform(-LIP_PITCH_JITTER, LIP_PITCH_JITTER)
        start_x = box[0] - scoop.BOX_INNER[0] + dx + START_GAP
        end_x = self._drag_end_x(box, lip_pitch)
        y = box[1] + lane + self.rng.uniform(-LANE_JITTER, LANE_JITTER)
        low = floor + dx * np.sin(lip_pitch) + tuning.drag_clearance
        top = box[2] + scoop.BOX_HEIGHT
        self.enter_lane([start_x, y, top + ENTRY_HEIGHT], lip_pitch)
        self._move_scoop([start_x, y, low], lip_pitch, speed=LOWER_SPEED)
        self._move_scoop([end_x, y, low], lip_pitch, speed=DRAG_SPEED)
        self._tip_back(end_x, y, low, lip_pitch)
        self._move_scoop([end_x - LIFT_BACK, y, top + LIFT_HEIGHT], tuning.tip_back, speed=LIFT_SPEED)
        bin_pos = task.bin_pos(model, data)
        self._before_pour(bin_pos)
        over = [bin_pos[0] - POUR_BEHIND, bin_pos[1], bin_pos[2] + scoop.BIN_HEIGHT + tuning.pour_height]
        pour = self.over_bin(over)
        self._move_scoop(over, pour, speed=POUR_SPEED * tuning.transit_gain)
        self._move_scoop([over[0], over[1], over[2] + POUR_RISE], POURED_PITCH, speed=POUR_SPEED * tuning.transit_gain)
        self._after_pour()

    def _drag_end_x(self, box: np.ndarray, lip_pitch: float) -> float:
        """World x of the scoop frame at the end of the drag."""
        return box[0] + scoop.BOX_INNER[0] - DISH[0] - self.TUNING.drag_end_gap

    def _tip_back(self, end_x: float, y: float, low: float, lip_pitch: float) -> None:
        """Tip the dish back at the far wall (it rises :attr:`ScoopTuning.tip_rise`)."""
        tuning = self.TUNING
        self._move_scoop([end_x, y, low + tuning.tip_rise], tuning.tip_back, speed=tuning.tip_speed)

    # ---- helpers ---------------------------------------------------------------------------------------------
    def in_bin(self) -> float:
        """The fraction of the particles in the bin now (privileged)."""
        return self.env.task_obj.in_bin(self.env.model, self.env.data).mean()

    def _extra_lane(self) -> float:
        """The lateral offset of an extra pass from the box centre line."""
        if self.TUNING.extra_lanes is None:
            return float(self.rng.uniform(-RANDOM_LANE, RANDOM_LANE))
        return fullest_lane(self, *self.TUNING.extra_lanes)

    def _scoop(self) -> np.ndarray:
        body = self.env.data.body(self.env.task_obj.scoop_body)
        return geometry.se3(body.xmat.reshape(3, 3), body.xpos)

    def _measure_grasp(self) -> None:
        """The scoop-to-hand transform, measured from the current states."""
        self._scoop_from_palm = geometry.se3_inverse(self._scoop()) @ self.env.world_from_site(self.ee.ee_site)

    def _hand_for_scoop(self, pos, pitch: float) -> tuple[np.ndarray, np.ndarray]:
        """The hand pose (position, rotation) that puts the scoop frame at ``pos`` with the dish pitched ``pitch``."""
        world_palm = geometry.se3(geometry.rot_y(pitch), np.asarray(pos, dtype=float)) @ self._scoop_from_palm
        return world_palm[:3, 3], world_palm[:3, :3]

    def _move_scoop(self, pos, pitch: float, speed: float = SPEED) -> None:
        """Queue the hand pose that puts the scoop frame at ``pos`` with the dish pitched ``pitch`` (front down)."""
        self.move(*self._hand_for_scoop(pos, pitch), speed=speed)


class ToolScoopExpert(ScoopExpert):
    """Scoop with a robot whose tool is the scoop (Z1): the same passes, no grasp, and the tool is set down on
    the ledge at the end and held there; while the bin holds less than the target, and there is time, it lifts off
    for another pass. A rigid tool has no grasp compliance, so its lip is pressed slightly into the floor while
    dragging, and a rigid dish keeps its catch when tipped back further and slower."""

    TUNING = ScoopTuning(
        extra_lanes=(-0.04, 0.04, 17),  # the dish stays clear of the box's side walls
        drag_clearance=-0.003,
        tip_back=-0.7,
        tip_speed=0.07,
        extra_pass_before=340,  # the tool needs no release: a pass, the return and a hold fit in the rest
    )

    def grasp_handle(self) -> Iterator[bool]:
        """The tool is the scoop: nothing to grasp."""
        yield from ()

    def let_go(self) -> Iterator[bool]:
        """Hold the tool on the ledge; lift it off for another pass while the bin holds too little."""
        task = self.env.task_obj
        while True:
            self.grip(0.0, steps=TOOL_HOLD_STEPS)  # the tool has no grip: this holds the pose on the ledge
            yield True
            if self.in_bin() < task.success_fraction and self.steps < self.TUNING.extra_pass_before:
                break
        self._move_scoop(task.rest_pose(self.env.model, self.env.data) + UP * RETURN_HEIGHT, 0.0, TOOL_LIFT_SPEED)
        self._scoop_pass(self._extra_lane())
        yield True
        yield from self.finish()


def scoop_expert(env: EgoXEnv, rng: np.random.Generator) -> ScoopExpert:
    """The Scoop task's default expert: :class:`ToolScoopExpert` for a robot whose tool is the scoop, else
    :class:`ScoopExpert`."""
    return (ToolScoopExpert if env.robot.tool_body else ScoopExpert)(env, rng)
