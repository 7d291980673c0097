"""LocoMan experts: the trunk walks (kinematically, through the body-pose action) behind each object, then the
lifted front-right leg picks and places with its gripper.

The trunk keeps its height and stays behind the work area: its front feet (right below the front hips) never go
past :attr:`SHOULDER_MAX_X`, so the standing legs cannot touch an object. While the trunk walks, the leg keeps its
pose relative to the trunk (its world target is carried along). Reaching far ahead with the leg works best with
the gripper leaned forward about its closing axis, so grasps are top-down and carrying and placing lean it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs.experts.base import BODY, SPEED, Expert, KeyPose, face_yaw, yaw_of
from lerobot_egox.envs.experts.scoop import (
    CARRY_PITCH,
    POUR_JITTER,
    POUR_PITCH,
    ScoopExpert,
    ScoopTuning,
    ToolScoopExpert,
)
from lerobot_egox.envs.robot import TABLE_HEIGHT
from lerobot_egox.envs.sort import CONTAINER_INNER, Block

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

WALK_SPEED = 0.3  # m/s of the trunk
GRASP_REACH = 0.22  # gripper ahead of the front-right thigh joint when grasping a block ...
PLACE_REACH = 0.36  # ... and when releasing one over a container (leaned forward)
CARRY_LEAN = 0.5  # rad the gripper leans forward about its closing axis while carrying ...
PLACE_LEAN = 0.8  # ... and while releasing
JAW_GAP = 0.01  # while approaching a block each jaw stands this far off its face ...
JAW_REACH = 0.02  # ... and its outer side reaches this far beyond the face; a jaw's half width across
JAW_HALF_WIDTH = 0.012
RETRIES = 2  # grasps tried again per block when it did not come up with the gripper


def leaned(rot: np.ndarray, lean: float) -> np.ndarray:
    """``rot`` turned about the world y axis so that a downward approach leans ``lean`` rad forward (+x)."""
    return geometry.rot_y(-lean) @ rot


@dataclass
class WalkKey(KeyPose):
    """A body key pose with the pose and grip the active end effector reaches, moving in the trunk's frame, by the
    time the trunk gets there (the other end effectors keep their poses relative to the trunk)."""

    hand: tuple[np.ndarray, np.ndarray, float] | None = None
    hand_side: str = ""


class Walker(Expert):
    """Trunk key poses given by the front-right thigh joint's position on the table plan, and end effectors that
    move in the trunk's frame while it walks."""

    SHOULDER_MAX_X = 0.17  # world x the front hips (and the feet below them) never pass: Sort blocks from 0.225

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        data = env.data
        trunk = data.body(env.robot.body_frame)
        world_trunk = geometry.se3(trunk.xmat.reshape(3, 3), trunk.xpos)
        trunk_from_world = geometry.se3_inverse(world_trunk)
        self._trunk_from_fu = trunk_from_world @ env.world_from_fu()
        hip = data.body("FR_hip")
        shoulder = hip.xpos + hip.xmat.reshape(3, 3) @ np.array([0.0, -0.08, 0.0])
        self._shoulder = geometry.transform_points(trunk_from_world, shoulder[None])[0]
        self._trunk_z = float(trunk.xpos[2])

    def walk(self, shoulder_xy, yaw: float = 0.0, hand=None, speed: float = WALK_SPEED) -> None:
        """Queue a trunk pose that puts the front-right thigh joint over ``shoulder_xy`` (x capped at
        :attr:`SHOULDER_MAX_X`), the trunk turned ``yaw``; the active end effector reaches the world pose ``hand``
        ``(pos, rot, grip)`` meanwhile (default: it keeps its pose relative to the trunk)."""
        x, y = min(float(shoulder_xy[0]), self.SHOULDER_MAX_X), float(shoulder_xy[1])
        rot = geometry.rot_z(yaw)
        pos = np.array([x, y, 0.0]) - rot @ np.array([*self._shoulder[:2], 0.0])
        world_fu = geometry.se3(rot, np.array([pos[0], pos[1], self._trunk_z])) @ self._trunk_from_fu
        body, ee = self._last(BODY), self._last()
        if hand is None:
            carried = world_fu @ geometry.se3_inverse(geometry.se3(body.rot, body.pos)) @ geometry.se3(ee.rot, ee.pos)
            hand = (carried[:3, 3], carried[:3, :3], ee.grip)
        hand = (np.asarray(hand[0], dtype=float), hand[1], float(hand[2]))
        steps = max(self._steps(body, world_fu[:3, 3], world_fu[:3, :3], speed), self._steps(ee, *hand[:2], SPEED))
        self._queue.append(WalkKey(world_fu[:3, 3], world_fu[:3, :3], 0.0, steps, BODY, hand, self.side))

    def walk_yaw(self) -> float:
        return float(self.rng.uniform(-0.02, 0.02))

    def _last(self, side: str | None = None) -> KeyPose:
        side = side or self.side
        for key in reversed(self._queue):
            if key.side == side:
                return key
            if isinstance(key, WalkKey) and key.hand_side == side:
                return KeyPose(*key.hand, 0, side)
        pos, rot, grip = self._current[side]
        return KeyPose(pos, rot, grip, 0, side)

    def act(self) -> np.ndarray:
        """The next EgoX action (:meth:`Expert.act`, with the end effectors moving in the trunk's frame during a
        walk)."""
        self.steps += 1
        if not self._segment:
            if not self._queue and not self.done and not self.plan():
                self.done = True  # back to the start: the trunk walks home while the gripper opens at its home
                body = self._home[BODY]
                self._queue.append(WalkKey(*body, 0.0, 30, BODY, (*self._home[self.side], 0.0), self.side))
            if self._queue:
                self._segment = self._interpolate(self._queue.popleft())
        if self._segment:
            for side, pos, rot, grip in self._segment.pop(0):
                self._current[side] = (pos, rot, grip)
        return self.action()

    def _interpolate(self, key: KeyPose) -> list:
        """Per step, the (side, pos, rot, grip) targets that change."""
        pos0, rot0, grip0 = self._current[key.side]
        start = geometry.se3(rot0, pos0)
        moving = {}
        if isinstance(key, WalkKey):
            fu_from_world0 = geometry.se3_inverse(start)
            fu_from_world1 = geometry.se3_inverse(geometry.se3(key.rot, key.pos))
            for side, (pos, rot, grip) in self._current.items():
                if side == BODY:
                    continue
                local = fu_from_world0 @ geometry.se3(rot, pos)
                end = local if side != key.hand_side else fu_from_world1 @ geometry.se3(key.hand[1], key.hand[0])
                moving[side] = (local, end, grip, key.hand[2] if side == key.hand_side else grip)
        out = []
        for k in range(1, key.steps + 1):
            a = k / key.steps
            a = a * a * (3 - 2 * a)  # smooth start and stop
            pos, rot = pos0 + (key.pos - pos0) * a, geometry.slerp(rot0, key.rot, a)
            row = [(key.side, pos, rot, grip0 + (key.grip - grip0) * a)]
            world_fu = geometry.se3(rot, pos)
            for side, (local0, local1, g0, g1) in moving.items():
                shift = local0[:3, 3] + (local1[:3, 3] - local0[:3, 3]) * a
                local = geometry.se3(geometry.slerp(local0[:3, :3], local1[:3, :3], a), shift)
                world = world_fu @ local
                row.append((side, world[:3, 3], world[:3, :3], g0 + (g1 - g0) * a))
            out.append(row)
        return out


class LocoManSortExpert(Walker):
    """Sort: walk behind the block, pick it top-down, walk behind its container, lean forward and release (blocks
    in random order, as :class:`SortExpert`; the nearest across first)."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._todo = list(rng.permutation(len(env.task_obj.blocks)))
        self._holding: Block | None = None
        self._tries: dict[int, int] = {}

    def _lifted(self, block: Block) -> bool:
        return bool(self.env.data.body(block.body).xpos[2] > TABLE_HEIGHT + block.half + 0.03)

    def obstacles(self, block: Block) -> np.ndarray:
        """Points (n, 2) on the outlines of everything on the table but ``block``: the other blocks, the
        container walls and the distractor."""
        task, data, model = self.env.task_obj, self.env.data, self.env.model
        square = np.array([[u, v] for u in np.linspace(-1, 1, 5) for v in (-1, 1)])
        square = np.vstack([square, square[:, ::-1]])
        points = []
        for other in task.blocks:
            if other is not block:
                body = data.body(other.body)
                points.append(body.xpos[:2] + other.half * square @ body.xmat.reshape(3, 3)[:2, :2].T)
        for name in task.containers.values():
            centre = data.mocap_pos[model.body(name).mocapid[0]][:2]
            points.append(centre + (CONTAINER_INNER + 0.003) * np.vstack([square, 0.5 * square]))
        if "fix_distractor" in [model.body(i).name for i in range(model.nbody)]:
            angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
            centre = data.mocap_pos[model.body("fix_distractor").mocapid[0]][:2]
            points.append(centre + 0.025 * np.stack([np.cos(angles), np.sin(angles)], axis=1))
        return np.vstack(points)

    def clear_yaw(self, xy: np.ndarray, yaw: float, block: Block) -> float:
        """Of the four face-aligned yaws, the one whose open jaws stay furthest from every other object (the
        smallest yaw unless another is clearly better)."""
        rel = self.obstacles(block) - xy
        best, best_yaw = -1.0, yaw
        for candidate in sorted((yaw + k * np.pi / 2 for k in (-2, -1, 0, 1)), key=abs):
            along = np.abs(rel @ [np.cos(candidate), np.sin(candidate)])
            across = np.abs(rel @ [-np.sin(candidate), np.cos(candidate)])
            gap_along = np.maximum(np.maximum(block.half - along, along - block.half - JAW_REACH), 0.0)
            clearance = float(np.min(np.hypot(gap_along, np.maximum(across - JAW_HALF_WIDTH, 0.0))))
            if clearance > best + 0.005:
                best, best_yaw = clearance, candidate
        return float(best_yaw)

    def plan(self) -> bool:
        task = self.env.task_obj
        data, model = self.env.data, self.env.model
        depth = self.ee.grasp_depth
        carry_z = TABLE_HEIGHT + depth + 0.12
        if self._holding is not None and not self._lifted(self._holding):
            self._todo.insert(0, task.blocks.index(self._holding))  # missed it: pick it again from where it lies
            self._holding = None
        if self._holding is not None:
            # Place: walk behind the container while bringing the block (where it sits in the gripper) over its
            # near half, leaned forward; open there (the block drops a few centimetres into the container).
            block, self._holding = self._holding, None
            centre = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]][:2]
            goal = centre + np.array([-0.015, 0.0]) + self.rng.uniform(-0.005, 0.005, 2)
            rot = leaned(self._grasp_rot, PLACE_LEAN)
            offset = data.body(block.body).xpos - data.site(self.ee.ee_site).xpos
            in_hand = data.site(self.ee.ee_site).xmat.reshape(3, 3).T @ offset
            target = np.array([*goal, carry_z]) - rot @ in_hand
            target[2] = carry_z
            shoulder = goal + np.array([-PLACE_REACH + self.rng.uniform(-0.01, 0.01), self.rng.uniform(-0.01, 0.01)])
            self.walk(shoulder, self.walk_yaw(), hand=(target, rot, 1.0))
            self.grip(0.0, steps=6)
            return True
        if not self._todo:
            return False
        # Next: the block nearest (across the table) to where the gripper is, so that the trunk walks little.
        hand_y = self._last().pos[1]
        self._todo.sort(key=lambda i: abs(data.body(task.blocks[i].body).xpos[1] - hand_y) + self.rng.uniform(0, 0.05))
        index = self._todo.pop(0)
        block = task.blocks[index]
        self._tries[index] = self._tries.get(index, 0) + 1
        if self._tries[index] > 1 + RETRIES:
            return bool(self._todo) and self.plan()
        pos = data.body(block.body).xpos.copy()
        yaw = self.clear_yaw(pos[:2], face_yaw(yaw_of(data.body(block.body).xmat.reshape(3, 3))), block)
        self._grasp_rot = self.palm_down(yaw)
        grasp_z = max(pos[2] + depth, TABLE_HEIGHT + depth + 0.017)
        above = np.array([*pos[:2], grasp_z + 0.05]) + self.jitter()
        reach = GRASP_REACH + self.rng.uniform(-0.01, 0.01)
        shoulder = pos[:2] + np.array([-reach, self.rng.uniform(-0.015, 0.015)])
        pre_grasp = 1.0 - (block.half + JAW_GAP) / self.ee.open_posture[0]
        self.walk(shoulder, self.walk_yaw(), hand=(above, self._grasp_rot, pre_grasp))
        self.move(np.array([*pos[:2], grasp_z]) + self.jitter(0.002), speed=0.2)
        self.grip(1.0, steps=8)
        self.move([*pos[:2], carry_z], leaned(self._grasp_rot, CARRY_LEAN), speed=0.25)
        self._holding = block
        return True


class LocoManScoopExpert(Walker, ScoopExpert):
    """Scoop: walk behind the handle while reaching over it, grasp it; walk behind each lane while bringing the dish
    over the near wall; walk behind the bin while lifting the dish over it; walk back behind the ledge to put the
    scoop down (:class:`ScoopExpert` otherwise)."""

    SHOULDER_MAX_X = 0.23  # the litter box's near wall is at x 0.284 at the nearest
    TUNING = ScoopTuning(
        lanes=(0.0,),  # one planned pass along the middle; extra passes along the fullest lane while short of the
        extra_lanes=(-0.03, 0.03, 13),  # margin, or later (up to last_pass_before) while short of success; the
        # dish (half width 3.65 cm) stays clear of the box's side walls
        measure_each_pass=True,  # the scoop may turn in the gripper during a pass
        handle_approach=0.04,
        drag_clearance=-0.004,  # the lip is planned into the floor: the dish gives way a little in the gripper
        tip_back=ToolScoopExpert.TUNING.tip_back,  # a gripper holds the scoop stiffly: tip back far and slowly,
        tip_speed=ToolScoopExpert.TUNING.tip_speed,  # like a tool ...
        tip_rise=0.028,  # ... rising enough that its back edge stays off the floor
        pour_height=0.03,
        last_pass_before=290,
    )
    HANDLE_REACH = 0.14  # the gripper ahead of the front-right thigh joint at the handle ...
    DRAG_REACH = 0.12  # ... at the start of a drag (the dish is further ahead) ...
    POUR_REACH = 0.1  # ... and pouring over the bin

    def _walk_scoop(self, pos, pitch: float, reach: float, shoulder_at: np.ndarray | None = None) -> None:
        """Walk to put the front-right thigh joint ``reach`` behind the gripper pose of the scoop pose (``pos``,
        ``pitch``), or behind ``shoulder_at``, while the gripper brings the scoop there."""
        hand_pos, hand_rot = self._hand_for_scoop(pos, pitch)
        ahead = hand_pos if shoulder_at is None else shoulder_at
        offset = np.array([-reach + self.rng.uniform(-0.01, 0.01), self.rng.uniform(-0.01, 0.01)])
        self.walk(ahead[:2] + offset, self.walk_yaw(), hand=(hand_pos, hand_rot, self._last().grip))

    def approach_handle(self, handle: np.ndarray, above: np.ndarray, rot: np.ndarray) -> None:
        """Walk behind the handle while reaching over it."""
        shoulder = handle[:2] + np.array([-self.HANDLE_REACH + self.rng.uniform(-0.01, 0.01), 0.0])
        self.walk(shoulder, self.walk_yaw(), hand=(above, rot, 0.0))

    def enter_lane(self, pos, pitch: float) -> None:
        """Walk behind the lane while bringing the dish over the near wall."""
        self._walk_scoop(pos, pitch, self.DRAG_REACH)

    def over_bin(self, over) -> float:
        """Walk behind the bin while lifting the dish over it."""
        pour = POUR_PITCH + self.rng.uniform(-POUR_JITTER, POUR_JITTER)
        self._walk_scoop(over, CARRY_PITCH, self.POUR_REACH, shoulder_at=self._hand_for_scoop(over, pour)[0])
        return pour

    def return_scoop(self, pos) -> None:
        """Walk back behind the ledge."""
        self._walk_scoop(pos, 0.0, self.HANDLE_REACH)


# The expert of each task, by task name (registered in lerobot_egox.envs.registration).
EXPERTS = {
    "sort": LocoManSortExpert,
    "scoop": LocoManScoopExpert,
}
