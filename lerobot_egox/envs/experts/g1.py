"""G1 expert tuning: each arm works the blocks and containers it reaches best, grasp yaws the wrist can turn to,
and the Scoop handle grasped with the right hand closer to the palm."""

from __future__ import annotations

import numpy as np

from lerobot_egox.envs import scoop
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts.base import SCOOP_MARGIN, SPEED, UP, Expert, yaw_of
from lerobot_egox.envs.experts.scoop import ScoopExpert
from lerobot_egox.envs.experts.sort import SortExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT

SORT_SPEEDUP = 1.35
RELEASE_CLEARANCE = 0.02  # the block's bottom above the table when the hand opens in a container (floor + 1.4 cm)


class G1SortExpert(SortExpert):
    """Sort with two short arms: a block goes with the arm whose shoulder is nearest the farther of the block and
    its container, grasped at the face-aligned yaw nearest the direction from that shoulder to the block (the hand
    pinches along its x, so a yaw and its opposite are the same grasp: the one the wrist turns to is chosen)."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._shoulder = {
            ee.side: env.data.body(f"{ee.side}_shoulder_pitch_link").xpos[:2].copy() for ee in env.robot.end_effectors
        }

    def move(self, pos, rot: np.ndarray | None = None, grip: float | None = None, speed: float = SPEED) -> None:
        """:meth:`Expert.move` at :data:`SORT_SPEEDUP` times the speed: four blocks, each on a longer way (a hand
        goes home after its last block), fit the episode."""
        super().move(pos, rot, grip, speed * SORT_SPEEDUP)

    def plan(self) -> bool:
        if self._holding is None:
            return super().plan()
        # Place: the block itself over the container centre, the hand turned on the way to point from its shoulder
        # to the container (the short arm reaches the far containers only that way), lowered into the container
        # before the hand opens (the thumb pushes the block toward the fingers as they open: released high, the
        # block would be flung over a wall).
        task, data, model = self.env.task_obj, self.env.data, self.env.model
        block, self._holding = self._holding, None
        carry_z = TABLE_HEIGHT + self.ee.grasp_depth + 0.13
        site = self.env.world_from_site(self.ee.ee_site)
        local = site[:3, :3].T @ (data.body(block.body).xpos - site[:3, 3])  # the block in the hand frame
        container = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]][:2]
        rot = self.palm_down(self._natural_yaw(container))
        offset = rot @ local
        target = container - offset[:2]
        release_z = TABLE_HEIGHT + RELEASE_CLEARANCE + block.half - offset[2]
        self.move(np.array([*target, carry_z]) + self.jitter(), rot)
        self.move([*target, release_z], speed=0.15)
        self.grip(0.0, steps=8)
        self.move([*target, carry_z], speed=0.2)
        if not self._todo or self._next_side() != self.side:
            self.move(*self._home[self.side])  # out of the other hand's way
        return True

    def _natural_yaw(self, xy: np.ndarray) -> float:
        """The yaw of the direction from the active arm's shoulder to ``xy``."""
        return float(np.arctan2(*(xy - self._shoulder[self.side])[::-1]))

    def _next_side(self) -> str:
        task, data, model = self.env.task_obj, self.env.data, self.env.model
        block = task.blocks[self._todo[0]]
        container = data.mocap_pos[model.body(task.containers[block.color]).mocapid[0]][:2]
        return self.side_for(data.body(block.body).xpos[:2], container)

    def side_for(self, block_xy: np.ndarray, container_xy: np.ndarray) -> str:
        def reach(side: str) -> float:
            shoulder = self._shoulder[side]
            return max(np.linalg.norm(block_xy - shoulder), np.linalg.norm(container_xy - shoulder))

        return min(self._shoulder, key=reach)

    def grasp_yaw(self, xy: np.ndarray, yaw: float, others: list[np.ndarray]) -> float:
        """Of the face-aligned yaws within a quarter turn of the shoulder-to-block direction, the nearest to it whose
        closing sweep misses the other blocks."""
        natural = self._natural_yaw(xy)
        nearest = natural + (yaw - natural + np.pi / 4) % (np.pi / 2) - np.pi / 4
        candidates = (nearest, nearest - np.pi / 2 if nearest > natural else nearest + np.pi / 2)
        return self.first_clear_yaw(xy, candidates, others)


class G1ScoopExpert(ScoopExpert):
    """Scoop with the right hand (the ledge is on its side). The curled fingers and the thumb close into a loop
    around the handle that is about a centimetre deeper than the handle is tall, so the scoop pitches in the hand
    until the handle wedges in the loop: the dish is planned steeply front-down and deep into the floor, and it
    then drags with its lip on the floor at about 0.5 rad. The drag pushes the litter ahead of the lip to the far
    wall, where the lip stops just short of the wall and the dish tips back over the pile."""

    HANDLE_DEPTH = 0.02  # palm face above the handle's centre line
    DRAG_CLEARANCE = -0.02  # planned into the floor: the handle wedges in the loop
    LIP_PITCH = 0.6  # rad, front-down while dragging (planned; about 0.5 reached)
    END_GAP = 0.003  # the lip's planned gap to the far wall at the end of the drag
    TIP_BACK = (-0.7, 0.08)  # tipped back far: the scoop sags front-down in the loose grasp when lifted
    LIFT_SPEED = 0.08  # m/s of the dish's first rise out of the box: a jerk swings the scoop in the loose grasp
    TIP_LIFT = 0.005  # the lip above the drag height once tipped back
    LANES = (-0.032, 0.012)  # the curled fingers reach past the dish on +y: the lanes keep them off the +y wall
    LANE_STEPS = 12  # candidate lanes (within LANES) for the passes after the first
    TRANSIT_GAIN = 1.3  # speed-up of the scoop's moves outside the litter
    EXTRA_PASS_BEFORE = 280  # the faster transit moves fit an extra pass started this late

    def plan(self) -> bool:
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        if self._phase == "scoop" and task.in_bin(model, data).mean() >= SCOOP_MARGIN * task.success_fraction:
            self._phase = "return"  # enough in the bin already: the remaining planned passes are skipped
        if self._phase == "scoop" and len(self._lanes) < len(self.LANES):
            self._lanes = [self._extra_lane() for _ in self._lanes]  # after the first pass: the fullest lane
        if self._phase != "grasp":
            return super().plan()
        scoop_pose = self._scoop()
        grip = scoop_pose[:3, :3] @ np.array([scoop.GRIP_X, 0.0, scoop.GRIP_Z]) + scoop_pose[:3, 3]
        rot = self.palm_down(yaw_of(scoop_pose[:3, :3]) + np.pi / 2)  # fingers across the handle
        self.move(grip + UP * (self.HANDLE_DEPTH + 0.08) + self.jitter(), rot, 0.0)
        self.move(grip + UP * self.HANDLE_DEPTH + self.jitter(0.002), speed=0.2)
        self.grip(1.0, steps=10)
        self.move(grip + UP * (self.HANDLE_DEPTH + 0.07), speed=0.15)
        self._phase = "grasped"
        return True

    def _extra_lane(self) -> float:
        """Of :attr:`LANE_STEPS` lanes spanning :attr:`LANES`, the one whose dish-wide strip holds the most
        particles still in the box (privileged positions), with a random pick among equally full lanes."""
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        rel = task.particle_positions(data) - task.box_pos(model, data)
        in_box = (np.abs(rel[:, 0]) < scoop.BOX_INNER[0]) & (np.abs(rel[:, 1]) < scoop.BOX_INNER[1])
        in_box &= rel[:, 2] < scoop.BOX_HEIGHT
        lanes = np.linspace(*self.LANES, self.LANE_STEPS)
        counts = np.array([(in_box & (np.abs(rel[:, 1] - lane) < scoop.DISH[1] - 0.005)).sum() for lane in lanes])
        return float(self.rng.choice(lanes[counts == counts.max()]))

    def _scoop_pass(self, lane: float) -> None:
        """:meth:`ScoopExpert._scoop_pass` with the dish pitched :attr:`LIP_PITCH` front-down and pressed
        :attr:`DRAG_CLEARANCE` into the floor while dragging, the drag ending with the lip :attr:`END_GAP` short of
        the far wall, and the moves outside the litter :attr:`TRANSIT_GAIN` times faster."""
        task, model, data = self.env.task_obj, self.env.model, self.env.data
        box = task.box_pos(model, data)
        floor = box[2] + scoop.BOX_WALL
        dx = scoop.DISH[0]
        fast = self.TRANSIT_GAIN
        lip_pitch = self.LIP_PITCH + self.rng.uniform(-0.03, 0.03)
        start_x = box[0] - scoop.BOX_INNER[0] + dx + 0.008
        end_x = box[0] + scoop.BOX_INNER[0] - dx * np.cos(lip_pitch) - self.END_GAP
        y = box[1] + lane + self.rng.uniform(-0.005, 0.005)
        low = floor + dx * np.sin(lip_pitch) + self.DRAG_CLEARANCE
        top = box[2] + scoop.BOX_HEIGHT
        self._move_scoop([start_x, y, top + 0.05], lip_pitch, speed=0.25 * fast)
        self._move_scoop([start_x, y, low], lip_pitch, speed=0.12)
        self._move_scoop([end_x, y, low], lip_pitch, speed=0.1)
        tip_pitch, tip_speed = self.TIP_BACK
        # Tip back with the dish frame planned as if it turned about the lip on the floor, i.e. below the floor: the
        # rear edge is pressed down (the grasp gives), which keeps the pile at the far wall sliding into the dish.
        tip_z = floor + self.DRAG_CLEARANCE + self.TIP_LIFT + dx * np.sin(tip_pitch)
        self._move_scoop([end_x + dx * (np.cos(lip_pitch) - np.cos(tip_pitch)), y, tip_z], tip_pitch, speed=tip_speed)
        self._move_scoop([end_x - 0.01, y, top + 0.03], tip_pitch, speed=self.LIFT_SPEED)  # no swing in the grasp
        self._move_scoop([end_x - 0.02, y, top + 0.1], tip_pitch, speed=0.2)
        bin_pos = task.bin_pos(model, data)
        over = [bin_pos[0] - 0.03, bin_pos[1], bin_pos[2] + scoop.BIN_HEIGHT + 0.07]
        self._move_scoop(over, -0.4, speed=0.25 * fast)
        self._move_scoop(over, 0.9 + self.rng.uniform(-0.1, 0.1), speed=0.2 * fast)
        self._move_scoop([over[0], over[1], over[2] + 0.02], -0.2, speed=0.2 * fast)


def make_expert(env: EgoXEnv, rng: np.random.Generator) -> Expert:
    """The G1 expert of an env's task."""
    if env.task == "scoop":
        return G1ScoopExpert(env, rng, side="right")
    return G1SortExpert(env, rng)
