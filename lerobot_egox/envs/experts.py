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
UP = np.array([0.0, 0.0, 1.0])
PRE_GRASP = 0.35  # grip level while approaching an object: fingers half closed, clear of neighbours
SWEEP = (0.13, 0.075)  # half extents (along, across) of the area the closing hand sweeps, metres
SCOOP_MARGIN = 1.3  # the Scoop expert aims for this multiple of the task's success fraction in the bin
PALM_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # hand x forward, palm facing down


@dataclass
class KeyPose:
    """A world-frame end-effector key pose (position, rotation) and grip, reached after ``steps`` control steps."""

    pos: np.ndarray
    rot: np.ndarray
    grip: float
    steps: int


def face_yaw(yaw: float) -> float:
    """The yaw in [-pi/4, pi/4] aligned with a face normal of a square object at ``yaw``."""
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def yaw_of(rotation: np.ndarray) -> float:
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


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
        self._rot = world_ee[:3, :3].copy()
        self._grip = 0.0
        self._home = (self._pos.copy(), self._rot.copy())
        self._queue: deque[KeyPose] = deque()
        self._segment: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.done = False
        self.steps = 0

    # ---- planning helpers ------------------------------------------------------------------------------
    def _last(self) -> KeyPose:
        return self._queue[-1] if self._queue else KeyPose(self._pos, self._rot, self._grip, 0)

    def move(self, pos, rot: np.ndarray | None = None, grip: float | None = None, speed: float = SPEED) -> None:
        """Queue a key pose, timed from the distance (and rotation) at a randomised speed (at least 2 steps)."""
        last = self._last()
        pos = np.asarray(pos, dtype=float)
        rot = last.rot if rot is None else rot
        grip = last.grip if grip is None else grip
        angle = np.arccos(np.clip((np.trace(last.rot.T @ rot) - 1) / 2, -1.0, 1.0))
        dist = np.linalg.norm(pos - last.pos) + 0.1 * angle
        steps = max(2, int(np.ceil(dist / (speed * self.rng.uniform(0.75, 1.25)) * layout.FPS)))
        self._queue.append(KeyPose(pos, rot, grip, steps))

    def grip(self, value: float, steps: int = 8) -> None:
        last = self._last()
        self._queue.append(KeyPose(last.pos, last.rot, value, steps + int(self.rng.integers(0, 3))))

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
                self.move(*self._home, grip=0.0)
            if self._queue:
                key = self._queue.popleft()
                start = (self._pos, self._rot, self._grip)
                for k in range(1, key.steps + 1):
                    a = k / key.steps
                    a = a * a * (3 - 2 * a)  # smooth start and stop
                    self._segment.append(
                        (
                            start[0] + (key.pos - start[0]) * a,
                            geometry.slerp(start[1], key.rot, a),
                            start[2] + (key.grip - start[2]) * a,
                        )
                    )
        if self._segment:
            self._pos, self._rot, self._grip = self._segment.pop(0)
        return self.action(self._pos, self._rot, self._grip)

    def action(self, pos: np.ndarray, rot: np.ndarray, grip: float) -> np.ndarray:
        """The EgoX action for a world EE target and a grip level."""
        fu_target = geometry.se3_inverse(self.env.world_from_fu()) @ geometry.se3(rot, pos)
        action = np.zeros(layout.ACTION.size, dtype=np.float32)
        off = layout.ACTION.offsets
        action[off[f"{self.ee.side}_ee_pose"]] = geometry.pose9_from_transform(fu_target)
        keypoints = (1 - grip) * self._open + grip * self._closed
        start = off[f"{self.ee.side}_ee_keypoints"].start
        action[start : start + keypoints.size] = keypoints.reshape(-1)
        return action * self.env.robot.spec.action_mask

    def palm_down(self, yaw: float) -> np.ndarray:
        return geometry.rot_z(yaw) @ PALM_DOWN


class SortExpert(Expert):
    """Pick each block top-down, carry it over its container, release it; one block per phase."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str = "right") -> None:
        super().__init__(env, rng, side)
        self._todo = list(rng.permutation(len(env.task_obj.blocks)))
        self._holding = None

    @staticmethod
    def grasp_yaw(xy: np.ndarray, yaw: float, others: list[np.ndarray]) -> float:
        """Of the four face-aligned yaws, the smallest whose closing sweep (along the hand's x) misses the other
        blocks."""
        candidates = sorted((yaw + k * np.pi / 2 for k in (-2, -1, 0, 1)), key=abs)
        for candidate in candidates:
            axis = np.array([np.cos(candidate), np.sin(candidate)])
            clear = all(abs((o - xy) @ axis) > SWEEP[0] or abs(np.cross(axis, o - xy)) > SWEEP[1] for o in others)
            if clear:
                return float(candidate)
        return float(candidates[0])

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
            self.move(np.array([*target, carry_z]) + self.jitter())
            self.move([*target, carry_z - 0.05], speed=0.15)
            self.grip(0.0, steps=8)
            self.move([*target, carry_z], speed=0.2)
            return True
        if not self._todo:
            return False
        block = task.blocks[self._todo.pop(0)]
        pos = data.body(block.body).xpos.copy()
        others = [data.body(b.body).xpos[:2] for b in task.blocks if b is not block]
        yaw = self.grasp_yaw(pos[:2], face_yaw(yaw_of(data.body(block.body).xmat.reshape(3, 3))), others)
        grasp_z = max(pos[2] + depth, TABLE_HEIGHT + depth + 0.017)
        self.move(np.array([*pos[:2], carry_z]) + self.jitter(), self.palm_down(yaw), PRE_GRASP)
        self.move(np.array([*pos[:2], grasp_z]) + self.jitter(0.002), speed=0.2)
        self.grip(1.0, steps=10)
        self.move([*pos[:2], carry_z], speed=0.2)
        self._holding = block
        return True


class ScoopExpert(Expert):
    """Grasp the scoop's handle, drag the tilted dish through the litter, lift it tipped back, dump it over the bin,
    and set the scoop back on the ledge. Scoop poses are planned for the scoop and mapped to the hand through the
    hand-to-scoop transform measured after the grasp."""

    LANES: tuple[float, ...] = (-0.03, 0.03)  # lateral offsets of the passes from the box centre line
    DRAG_CLEARANCE = 0.002  # planned height of the dish's lip above the box floor while dragging
    EXTRA_PASS_BEFORE = 250  # steps: later than this, no extra pass is started (it would not fit the episode)
    TIP_BACK = (-0.4, 0.1)  # pitch (rad) the dish is tipped back to at the far wall, and the speed of that move

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str = "right") -> None:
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
        from lerobot_egox.envs import scoop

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

    def _scoop_pass(self, lane: float) -> None:
        """One pass: lower the front-down dish at the near wall, drag it to the far wall, tip it back, lift it,
        tip it out over the bin."""
        from lerobot_egox.envs import scoop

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
        over = [bin_pos[0] - 0.03, bin_pos[1], bin_pos[2] + scoop.BIN_HEIGHT + 0.07]
        self._move_scoop(over, -0.4, speed=0.25)
        self._move_scoop(over, 0.9 + self.rng.uniform(-0.1, 0.1), speed=0.2)
        self._move_scoop([over[0], over[1], over[2] + 0.02], -0.2, speed=0.2)


class ToolScoopExpert(ScoopExpert):
    """Scoop with a robot whose tool is the scoop (Z1): the same passes, no grasp, and the tool is set down on
    the ledge at the end (and held there). A rigid tool has no grasp compliance, so its lip is pressed slightly
    into the floor while dragging."""

    DRAG_CLEARANCE = -0.003
    EXTRA_PASS_BEFORE = 340  # the tool needs no release: a pass, the return and a hold fit in the rest
    LANE_RANGE = 0.04  # metres: the dish stays clear of the box's side walls
    LANE_STEPS = 17
    TIP_BACK = (-0.7, 0.07)  # a rigid dish keeps its catch when tipped back further and slower

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str = "right") -> None:
        super().__init__(env, rng, side)
        self._phase = "grasped"

    def _extra_lane(self) -> float:
        """The lane whose dish-wide strip holds the most particles still in the box (privileged positions), with a
        random pick among equally full lanes."""
        from lerobot_egox.envs import scoop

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


def make_expert(env: EgoXEnv, rng: np.random.Generator) -> Expert:
    """The scripted expert for an env's task and embodiment (after ``env.reset``)."""
    if env.task == "scoop":
        return (ToolScoopExpert if env.robot.tool_body else ScoopExpert)(env, rng)
    return SortExpert(env, rng)
