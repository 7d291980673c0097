"""The Gymnasium env: one embodiment in one task; EgoX observations and actions at the EgoX fps."""

from __future__ import annotations

import copy
from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.envs.controller import Controller
from lerobot_egox.envs.registration import SIMULATED, simulated_embodiment, simulated_task
from lerobot_egox.envs.scene import SUBSTEPS, compiled_model, set_render_quality
from lerobot_egox.envs.tasks import Evaluation

SETTLE_STEPS = 60  # physics steps after a reset, before the first observation
CAMERA_FORWARD = np.array([0.0, 0.0, -1.0])  # MuJoCo cameras look along their -z


class EgoXEnv(gym.Env):
    """An EgoX MuJoCo task.

    Observation: ``pixels/main`` (H, W, 3) uint8 from the main camera, ``agent_pos`` the EgoX
    ``observation.state`` (105), ``state_mask`` / ``action_mask`` (float32 0/1), ``embodiment_id`` (1,).
    Action: an EgoX ``action`` vector; slots outside the embodiment's action mask are ignored. Any finite action
    is safe: the controller drops out-of-bounds and degenerate targets (see :mod:`lerobot_egox.envs.controller`);
    NaN or inf in a commanded slot raises ``ValueError``.
    Reward: the increase of the task score, so an episode's return is its final score.
    ``info``: ``is_success``, ``score``, the task's per-substep credits, and ``controller_fallbacks``: the targets
    the controller dropped and the IK solves it abandoned since the reset.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": layout.FPS}

    def __init__(
        self,
        embodiment: str = "xarm7",
        task: str = "sort",
        variant: str = "id",
        image_size: tuple[int, int] = layout.DEFAULT_IMAGE_SIZE,
        render_mode: str = "rgb_array",
        obs_type: str = "pixels_agent_pos",
    ) -> None:
        if obs_type not in ("pixels_agent_pos", "agent_pos"):
            raise ValueError(f"obs_type must be 'pixels_agent_pos' or 'agent_pos', got {obs_type!r}")
        self.obs_type = obs_type
        if task not in SIMULATED.get(embodiment, ()):
            raise ValueError(f"{embodiment}/{task} is not simulated; simulated: {SIMULATED}")
        self.robot = simulated_embodiment(embodiment).robot
        self.task_obj = simulated_task(task).task(variant, self.robot.tool_body)
        self.task = task
        self.variant = variant
        self.render_mode = render_mode
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.model = copy.deepcopy(compiled_model(embodiment, task, variant))
        self.data = mujoco.MjData(self.model)
        self.controller = Controller(self.robot, self.model)
        self._renderer: mujoco.Renderer | None = None
        self._frame: np.ndarray | None = None  # the main-camera frame of the current state, once rendered
        self._camera = self.model.camera(self.robot.camera).id
        self._fu0 = np.eye(4)
        self._score = 0.0
        self._last: Evaluation | None = None
        h, w = self.image_size
        box = gym.spaces.Box
        spaces = {
            "agent_pos": box(-np.inf, np.inf, (layout.STATE.size,), np.float32),
            "state_mask": box(0, 1, (layout.STATE.size,), np.float32),
            "action_mask": box(0, 1, (layout.ACTION.size,), np.float32),
            "embodiment_id": box(0, 255, (1,), np.float32),
        }
        if obs_type == "pixels_agent_pos":
            spaces["pixels"] = gym.spaces.Dict({"main": box(0, 255, (h, w, 3), np.uint8)})
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = box(-np.inf, np.inf, (layout.ACTION.size,), np.float32)
        spec = self.robot.spec
        self._state_joints = np.array([model_qadr(self.model, j) for j in spec.joint_names], dtype=int)
        self._state_ee_joints = np.array([model_qadr(self.model, j) for j in spec.ee_joint_names], dtype=int)

    # ---- frames -------------------------------------------------------------------------------------------
    def world_from_camera(self) -> np.ndarray:
        return geometry.se3(self.data.cam_xmat[self._camera].reshape(3, 3), self.data.cam_xpos[self._camera])

    def world_from_fu(self) -> np.ndarray:
        """The current unified egocentric frame F_u in world coordinates."""
        return geometry.gravity_aligned_frame(self.world_from_camera(), CAMERA_FORWARD)

    @property
    def world_from_fu0(self) -> np.ndarray:
        """F_u at the episode's first observation, in world coordinates."""
        return self._fu0

    def world_from_site(self, site: str) -> np.ndarray:
        s = self.data.site(site)
        return geometry.se3(s.xmat.reshape(3, 3), s.xpos)

    # ---- gym API ------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self._frame = None
        for joint, value in self.robot.home.items():
            self.data.qpos[model_qadr(self.model, joint)] = value
        for ee in self.robot.end_effectors:
            for coupling in ee.coupled:
                q_leader = self.data.qpos[model_qadr(self.model, coupling.leader)]
                self.data.qpos[model_qadr(self.model, coupling.follower)] = coupling.follower_position(q_leader)
        self.task_obj.reset(self.model, self.data, self.np_random)
        mujoco.mj_forward(self.model, self.data)
        self.controller.reset(self.data, self.world_from_fu())
        self.controller.apply(self.controller.targets, self.data)
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(self.model, self.data)
        self._fu0 = self.world_from_fu()
        self._last = self.task_obj.evaluate(self.model, self.data)
        self._score = self._last.score
        return self._observation(), self._info()

    def step(self, action: np.ndarray):
        if self._last is None:
            raise gym.error.ResetNeeded("EgoXEnv.step() called before reset(): call reset() first")
        previous = self.controller.targets.copy()
        targets = self.controller.command(np.asarray(action), self.world_from_fu(), self._fu0)
        self._frame = None
        for k in range(1, SUBSTEPS + 1):
            self.controller.apply(previous + (targets - previous) * (k / SUBSTEPS), self.data)
            mujoco.mj_step(self.model, self.data)
        self._last = self.task_obj.evaluate(self.model, self.data)
        reward = self._last.score - self._score
        self._score = self._last.score
        return self._observation(), float(reward), self._last.is_success, False, self._info()

    def render(self) -> np.ndarray:
        """The main-camera frame (H, W, 3) uint8 of the current state. It is rendered once per reset or step: the
        observation's ``pixels/main`` and a video frame (``lerobot-eval`` records one per step) share it."""
        if self._frame is None:
            if self._renderer is None:
                h, w = self.image_size
                set_render_quality(self.model, self.image_size)
                self._renderer = mujoco.Renderer(self.model, h, w)
            self._renderer.update_scene(self.data, self._camera)
            self._frame = self._renderer.render().copy()
        return self._frame.copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- EgoX observation ---------------------------------------------------------------------------------
    @property
    def task_description(self) -> str:
        return self.task_obj.instruction

    @property
    def credits(self) -> dict[str, float]:
        """The task's per-substep credits at the last reset or step (the score is their mean)."""
        if self._last is None:
            raise RuntimeError("the env has not been reset: no credits yet")
        return dict(self._last.credits)

    def egox_state(self) -> np.ndarray:
        """The EgoX ``observation.state`` (105,) float32; slots the embodiment lacks stay 0."""
        spec = self.robot.spec
        state = np.zeros(layout.STATE.size, dtype=np.float32)
        off = layout.STATE.offsets
        fu = self.world_from_fu()
        fu_inv = geometry.se3_inverse(fu)
        state[off["body_pose"]] = geometry.pose9_from_transform(geometry.se3_inverse(self._fu0) @ fu)
        for ee in self.robot.end_effectors:
            world_ee = self.world_from_site(ee.ee_site)
            state[off[f"{ee.side}_ee_pose"]] = geometry.pose9_from_transform(fu_inv @ world_ee)
            if ee.keypoint_sites:
                pts = np.stack([self.data.site(s).xpos for s in ee.keypoint_sites])
                local = geometry.transform_points(geometry.se3_inverse(world_ee), pts)
                start = off[f"{ee.side}_ee_keypoints"].start
                state[start : start + local.size] = local.reshape(-1)
        joints = off["robot_joints"].start
        state[joints : joints + len(self._state_joints)] = self.data.qpos[self._state_joints]
        ee_joints = off["ee_joints"].start
        state[ee_joints : ee_joints + len(self._state_ee_joints)] = self.data.qpos[self._state_ee_joints]
        return state * spec.state_mask

    def _observation(self) -> dict:
        spec = self.robot.spec
        obs = {
            "agent_pos": self.egox_state(),
            "state_mask": spec.state_mask.copy(),
            "action_mask": spec.action_mask.copy(),
            "embodiment_id": np.array([spec.id], dtype=np.float32),
        }
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = {"main": self.render()}
        return obs

    def _info(self) -> dict:
        assert self._last is not None
        return {
            "is_success": self._last.is_success,
            "score": self._last.score,
            **self._last.credits,
            "controller_fallbacks": self.controller.fallbacks,
        }


def model_qadr(model: mujoco.MjModel, joint: str) -> int:
    """qpos address of a named joint, with a clear error if the model lacks it."""
    try:
        return int(model.jnt_qposadr[model.joint(joint).id])
    except KeyError:
        raise KeyError(f"the MuJoCo model has no joint {joint!r}") from None
