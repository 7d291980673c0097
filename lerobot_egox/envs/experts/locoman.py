"""LocoMan experts: the trunk walks (kinematically, through the body-pose action) behind each object, then the
lifted front-right leg picks and places with its gripper.

The trunk keeps its height and stays behind the work area: its front feet (right below the front hips) never go
past :data:`SHOULDER_MAX_X`, so the standing legs cannot touch an object. While the trunk walks, the leg keeps its
pose relative to the trunk (its world target is carried along). Reaching far ahead with the leg works best with
the gripper leaned forward about its closing axis, so grasps are top-down and carrying and placing lean it.
"""

from __future__ import annotations

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts.base import BODY, PRE_GRASP, Expert, face_yaw, yaw_of
from lerobot_egox.envs.experts.scoop import ScoopExpert
from lerobot_egox.envs.experts.sort import SortExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT

SHOULDER_MAX_X = 0.17  # world x the front hips (and feet) never pass: objects start at x 0.225 at the nearest
WALK_SPEED = 0.25  # m/s of the trunk
GRASP_REACH = 0.22  # gripper ahead of the front-right thigh joint when grasping a block ...
PLACE_REACH = 0.36  # ... and when releasing one over a container (leaned forward)
CARRY_LEAN = 0.5  # rad the gripper leans forward about its closing axis while carrying ...
PLACE_LEAN = 0.8  # ... and while releasing


def leaned(rot: np.ndarray, lean: float) -> np.ndarray:
    """``rot`` turned about the world y axis so that a downward approach leans ``lean`` rad forward (+x)."""
    return geometry.rot_y(-lean) @ rot


class Walker(Expert):
    """Body key poses given as the front-right thigh joint's position on the ground plan; idle end effectors are
    carried with the trunk while it walks."""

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
        self._body_seen = self._current[BODY]

    def walk(self, shoulder_xy, yaw: float = 0.0, speed: float = WALK_SPEED) -> None:
        """Queue a trunk pose that puts the front-right thigh joint over ``shoulder_xy`` (x capped at
        :data:`SHOULDER_MAX_X`), the trunk turned ``yaw``."""
        x, y = min(float(shoulder_xy[0]), SHOULDER_MAX_X), float(shoulder_xy[1])
        rot = geometry.rot_z(yaw)
        pos = np.array([x, y, 0.0]) - rot @ np.array([*self._shoulder[:2], 0.0])
        world_trunk = geometry.se3(rot, np.array([pos[0], pos[1], self._trunk_z]))
        world_fu = world_trunk @ self._trunk_from_fu
        self.move_body(world_fu[:3, 3], yaw, speed=speed)

    def walk_yaw(self) -> float:
        return float(self.rng.uniform(-0.02, 0.02))

    def action(self) -> np.ndarray:
        body = self._current[BODY]
        if body is not self._body_seen:  # the trunk moved this step: carry the end effectors with it
            (pos, rot, _), (pos0, rot0, _) = body, self._body_seen
            delta = geometry.se3(rot, pos) @ geometry.se3_inverse(geometry.se3(rot0, pos0))
            for ee in self.env.robot.end_effectors:
                ee_pos, ee_rot, grip = self._current[ee.side]
                moved = delta @ geometry.se3(ee_rot, ee_pos)
                self._current[ee.side] = (moved[:3, 3], moved[:3, :3], grip)
            self._body_seen = body
        return super().action()


class LocoManSortExpert(Walker, SortExpert):
    """Sort: walk behind the block, pick it top-down, walk behind its container, lean forward and release."""

    def plan(self) -> bool:
        task = self.env.task_obj
        data, model = self.env.data, self.env.model
        depth = self.ee.grasp_depth
        carry_z = TABLE_HEIGHT + depth + 0.12
        if self._holding is not None:
            block, self._holding = self._holding, None
            centre = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]][:2]
            goal = centre + np.array([-0.015, 0.0])
            self.walk(goal + np.array([-PLACE_REACH + self.rng.uniform(-0.01, 0.01), self.rng.uniform(-0.01, 0.01)]))
            rot = leaned(self._grasp_rot, PLACE_LEAN)
            # The block's offset from the gripper once leaned: the pad centre sits `depth` along the approach.
            offset = rot[:2, 2] * depth
            self.move(np.array([*(goal - offset), carry_z]) + self.jitter(), rot)
            self.move([*(goal - offset), carry_z - 0.04], speed=0.15)
            self.grip(0.0, steps=6)
            self.move([*(goal - offset), carry_z], speed=0.2)
            return True
        if not self._todo:
            return False
        block = task.blocks[self._todo.pop(0)]
        pos = data.body(block.body).xpos.copy()
        others = [data.body(b.body).xpos[:2] for b in task.blocks if b is not block]
        yaw = self.grasp_yaw(pos[:2], face_yaw(yaw_of(data.body(block.body).xmat.reshape(3, 3))), others)
        reach = GRASP_REACH + self.rng.uniform(-0.01, 0.01)
        self.walk(pos[:2] + np.array([-reach, self.rng.uniform(-0.015, 0.015)]), self.walk_yaw())
        self._grasp_rot = self.palm_down(yaw)
        grasp_z = max(pos[2] + depth, TABLE_HEIGHT + depth + 0.017)
        self.move(np.array([*pos[:2], grasp_z + 0.05]) + self.jitter(), self._grasp_rot, PRE_GRASP)
        self.move(np.array([*pos[:2], grasp_z]) + self.jitter(0.002), speed=0.2)
        self.grip(1.0, steps=8)
        self.move([*pos[:2], carry_z], leaned(self._grasp_rot, CARRY_LEAN), speed=0.2)
        self._holding = block
        return True


class LocoManScoopExpert(Walker, ScoopExpert):
    """Scoop: walk behind the handle and grasp it; walk behind each lane before its pass and behind the bin before
    pouring; walk back behind the ledge to return the scoop."""


def make_expert(env: EgoXEnv, rng: np.random.Generator) -> Expert:
    """The LocoMan expert of the env's task."""
    return (LocoManScoopExpert if env.task == "scoop" else LocoManSortExpert)(env, rng)
