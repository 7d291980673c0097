"""G1 expert tuning: each arm works the blocks and containers it reaches best, grasp yaws the wrist can turn to,
and the Scoop handle grasped with the right hand closer to the palm."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox.envs import scoop
from lerobot_egox.envs.dish import DISH
from lerobot_egox.envs.experts.base import SPEED
from lerobot_egox.envs.experts.scoop import ScoopExpert, ScoopTuning
from lerobot_egox.envs.experts.sort import SortExpert
from lerobot_egox.envs.robot import TABLE_HEIGHT

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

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

    TUNING = ScoopTuning(
        lanes=(-0.032, 0.012),  # the curled fingers reach past the dish on +y: the lanes keep them off the +y wall
        extra_lanes=(-0.032, 0.012, 12),
        later_passes_fullest=True,
        enough_skips_passes=True,
        handle_depth=0.02,  # palm face above the handle's centre line
        lip_pitch=0.6,  # front-down while dragging (planned; about 0.5 reached)
        drag_clearance=-0.02,  # planned into the floor: the handle wedges in the loop
        tip_back=-0.7,  # tipped back far: the scoop sags front-down in the loose grasp when lifted
        tip_speed=0.08,
        transit_gain=1.3,
        extra_pass_before=280,  # the faster transit moves fit an extra pass started this late
    )
    END_GAP = 0.003  # m, the lip's planned gap to the far wall at the end of the drag
    TIP_LIFT = 0.005  # m, the lip above the drag height once tipped back
    FIRST_LIFT = (0.01, 0.03, 0.08)  # m back, m above the rim, m/s: the dish's first rise out of the box is slow (a
    # jerk swings the scoop in the loose grasp)

    def _drag_end_x(self, box: np.ndarray, lip_pitch: float) -> float:
        """The drag ends with the pitched dish's lip :attr:`END_GAP` short of the far wall."""
        return box[0] + scoop.BOX_INNER[0] - DISH[0] * np.cos(lip_pitch) - self.END_GAP

    def _tip_back(self, end_x: float, y: float, low: float, lip_pitch: float) -> None:
        """Tip back with the dish frame planned as if it turned about the lip on the floor, i.e. below the floor: the
        rear edge is pressed down (the grasp gives), which keeps the pile at the far wall sliding into the dish;
        then rise slowly out of the litter."""
        tuning, dx = self.TUNING, DISH[0]
        box = self.env.task_obj.box_pos(self.env.model, self.env.data)
        floor, top = box[2] + scoop.BOX_WALL, box[2] + scoop.BOX_HEIGHT
        tip_pitch = tuning.tip_back
        tip_z = floor + tuning.drag_clearance + self.TIP_LIFT + dx * np.sin(tip_pitch)
        tipped = [end_x + dx * (np.cos(lip_pitch) - np.cos(tip_pitch)), y, tip_z]
        self._move_scoop(tipped, tip_pitch, speed=tuning.tip_speed)
        back, height, speed = self.FIRST_LIFT
        self._move_scoop([end_x - back, y, top + height], tip_pitch, speed=speed)


# The expert of each task, by task name (registered in lerobot_egox.envs.registration).
EXPERTS = {"sort": G1SortExpert, "scoop": G1ScoopExpert}
