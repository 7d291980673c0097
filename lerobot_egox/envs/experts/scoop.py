"""The Scoop experts: with a grasped scoop (hands, grippers) and with a robot whose tool is the scoop (Z1)."""

from __future__ import annotations

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs import scoop
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts.base import SCOOP_MARGIN, SPEED, UP, Expert, yaw_of


class ScoopExpert(Expert):
    """Grasp the scoop's handle, drag the tilted dish through the litter, lift it tipped back, dump it over the bin,
    and set the scoop back on the ledge. Scoop poses are planned for the scoop and mapped to the hand through the
    hand-to-scoop transform measured after the grasp."""

    LANES: tuple[float, ...] = (-0.03, 0.03)  # lateral offsets of the passes from the box centre line
    DRAG_CLEARANCE = 0.002  # planned height of the dish's lip above the box floor while dragging
    EXTRA_PASS_BEFORE = 250  # steps: later than this, no extra pass is started (it would not fit the episode)
    TIP_BACK = (-0.4, 0.1)  # pitch (rad) the dish is tipped back to at the far wall, and the speed of that move

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._phase = "grasp"

    def _scoop(self) -> np.ndarray:
        body = self.env.data.body(self.env.task_obj.scoop_body)
        return geometry.se3(body.xmat.reshape(3, 3), body.xpos)

    def _measure_grasp(self) -> None:
        """The scoop-to-hand transform, measured from the current states."""
        self._scoop_from_palm = geometry.se3_inverse(self._scoop()) @ self.env.world_from_site(self.ee.ee_site)

    def _move_scoop(self, pos, pitch: float, speed: float = SPEED) -> None:
        """Queue the hand pose that puts the scoop frame at ``pos`` with the dish pitched ``pitch`` (front down)."""
        world_scoop = geometry.se3(geometry.rot_y(pitch), np.asarray(pos, dtype=float))
        world_palm = world_scoop @ self._scoop_from_palm
        self.move(world_palm[:3, 3], world_palm[:3, :3], speed=speed)

    def plan(self) -> bool:
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        depth = self.ee.grasp_depth
        if self._phase == "grasp":
            scoop_pose = self._scoop()
            grip = geometry.transform_points(scoop_pose, np.array([[scoop.GRIP_X, 0.0, scoop.GRIP_Z]]))[0]
            rot = self.palm_down(yaw_of(scoop_pose[:3, :3]) + np.pi / 2)  # fingers along the handle
            self.move(grip + UP * (depth + 0.08) + self.jitter(), rot, 0.0)
            self.move(grip + UP * depth + self.jitter(0.002), speed=0.2)
            self.grip(1.0, steps=10)
            self.move(grip + UP * (depth + 0.07), speed=0.15)
            self._phase = "grasped"
            return True
        if self._phase == "grasped":
            self._measure_grasp()
            self._lanes = list(self.rng.permutation(self.LANES))
            self._phase = "scoop"
        rest = task.rest_pose(model, data)
        if self._phase == "scoop":
            self._scoop_pass(self._lanes.pop(0))
            if not self._lanes:
                self._phase = "return"
            return True
        short = task.in_bin(model, data).mean() < SCOOP_MARGIN * task.success_fraction
        if self._phase == "return" and short and self.steps < self.EXTRA_PASS_BEFORE:
            self._scoop_pass(self._extra_lane())  # not enough in the bin yet: once more
            return True
        if self._phase == "return":
            self._move_scoop(rest + UP * 0.06, 0.0, speed=0.25)
            self._phase = "lower"
            return True
        if self._phase == "lower":
            self._measure_grasp()  # the scoop may have shifted in the hand while pouring
            self._move_scoop(rest + UP * 0.005, 0.0, speed=0.1)
            self._phase = "release"
            return True
        if self._phase == "release":
            self.grip(0.0, steps=8)
            self.move(self._last().pos + UP * 0.08, speed=0.15)
            self._phase = "done"
            return True
        return False

    def _extra_lane(self) -> float:
        """The lateral offset of an extra pass from the box centre line."""
        return float(self.rng.uniform(-0.035, 0.035))

    def _before_pour(self, bin_pos: np.ndarray) -> None:
        """Called in each pass after the lift, before the dish moves over the bin (a mobile robot shifts here)."""

    def _after_pour(self) -> None:
        """Called at the end of each pass, after the pour."""

    def _scoop_pass(self, lane: float) -> None:
        """One pass: lower the front-down dish at the near wall, drag it to the far wall, tip it back, lift it,
        tip it out over the bin."""
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        box = task.box_pos(model, data)
        floor = box[2] + scoop.BOX_WALL
        dx = scoop.DISH[0]
        lip_pitch = 0.12 + self.rng.uniform(-0.03, 0.03)
        start_x = box[0] - scoop.BOX_INNER[0] + dx + 0.008
        end_x = box[0] + scoop.BOX_INNER[0] - dx - 0.012
        y = box[1] + lane + self.rng.uniform(-0.005, 0.005)
        low = floor + dx * np.sin(lip_pitch) + self.DRAG_CLEARANCE
        top = box[2] + scoop.BOX_HEIGHT
        self._move_scoop([start_x, y, top + 0.05], lip_pitch, speed=0.25)
        self._move_scoop([start_x, y, low], lip_pitch, speed=0.12)
        self._move_scoop([end_x, y, low], lip_pitch, speed=0.1)
        tip_pitch, tip_speed = self.TIP_BACK
        self._move_scoop([end_x, y, low + 0.01], tip_pitch, speed=tip_speed)
        self._move_scoop([end_x - 0.02, y, top + 0.1], tip_pitch, speed=0.2)
        bin_pos = task.bin_pos(model, data)
        self._before_pour(bin_pos)
        over = [bin_pos[0] - 0.03, bin_pos[1], bin_pos[2] + scoop.BIN_HEIGHT + 0.07]
        self._move_scoop(over, -0.4, speed=0.25)
        self._move_scoop(over, 0.9 + self.rng.uniform(-0.1, 0.1), speed=0.2)
        self._move_scoop([over[0], over[1], over[2] + 0.02], -0.2, speed=0.2)
        self._after_pour()


class ToolScoopExpert(ScoopExpert):
    """Scoop with a robot whose tool is the scoop (Z1): the same passes, no grasp, and the tool is set down on
    the ledge at the end (and held there). A rigid tool has no grasp compliance, so its lip is pressed slightly
    into the floor while dragging."""

    DRAG_CLEARANCE = -0.003
    EXTRA_PASS_BEFORE = 340  # the tool needs no release: a pass, the return and a hold fit in the rest
    LANE_RANGE = 0.04  # metres: the dish stays clear of the box's side walls
    LANE_STEPS = 17
    TIP_BACK = (-0.7, 0.07)  # a rigid dish keeps its catch when tipped back further and slower

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._phase = "grasped"

    def _extra_lane(self) -> float:
        """The lane whose dish-wide strip holds the most particles still in the box (privileged positions), with a
        random pick among equally full lanes."""
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        box = task.box_pos(model, data)
        rel = task.particle_positions(data) - box
        in_box = (np.abs(rel[:, 0]) < scoop.BOX_INNER[0]) & (np.abs(rel[:, 1]) < scoop.BOX_INNER[1])
        in_box &= rel[:, 2] < scoop.BOX_HEIGHT
        lanes = np.linspace(-self.LANE_RANGE, self.LANE_RANGE, self.LANE_STEPS)
        counts = np.array([(in_box & (np.abs(rel[:, 1] - lane) < scoop.DISH[1] - 0.005)).sum() for lane in lanes])
        return float(self.rng.choice(lanes[counts == counts.max()]))

    def plan(self) -> bool:
        if self._phase == "release":
            self.grip(0.0, steps=30)  # the tool has no grip: this holds the pose on the ledge
            self._phase = "done"
            return True
        if self._phase == "done":
            task, model, data = self.env.task_obj, self.env.model, self.env.data
            if task.in_bin(model, data).mean() < task.success_fraction and self.steps < self.EXTRA_PASS_BEFORE:
                self._move_scoop(task.rest_pose(model, data) + UP * 0.06, 0.0, speed=0.15)  # lift off the ledge
                self._scoop_pass(self._extra_lane())
                self._phase = "return"
            else:
                self.grip(0.0, steps=30)  # keep the tool on the ledge until the episode ends
            return True
        return super().plan()
