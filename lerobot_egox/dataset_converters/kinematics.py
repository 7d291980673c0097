"""Forward kinematics of a user-supplied robot model (MJCF or URDF) with MuJoCo.

A model is a file path, or ``egox:<embodiment>`` for the project's own simulated embodiment (the robot alone, as
built in :mod:`lerobot_egox.envs`). Frames are named ``site:<name>``, ``body:<name>`` or ``camera:<name>`` (a bare
name is looked up as a site, then a body, then a camera). Poses are world-from-frame ``(4, 4)`` transforms after
setting joint positions.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from lerobot_egox import geometry

EGOX_MODEL_PREFIX = "egox:"
_KINDS = {"site": mujoco.mjtObj.mjOBJ_SITE, "body": mujoco.mjtObj.mjOBJ_BODY, "camera": mujoco.mjtObj.mjOBJ_CAMERA}
_SCALAR_JOINTS = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


class ForwardKinematics:
    """MuJoCo kinematics of one model: set named joints, read world poses of sites, bodies and cameras."""

    def __init__(self, model: str | Path) -> None:
        self.path = model
        try:
            if str(model).startswith(EGOX_MODEL_PREFIX):
                from lerobot_egox.envs.scene import kinematic_model

                self.model = kinematic_model(str(model).removeprefix(EGOX_MODEL_PREFIX))
            else:
                self.model = mujoco.MjModel.from_xml_path(str(model))
        except (ValueError, KeyError) as err:
            raise ValueError(f"{model}: cannot load the robot model: {err}") from None
        self.data = mujoco.MjData(self.model)

    def joint_addresses(self, names: Sequence[str]) -> np.ndarray:
        """``qpos`` addresses of 1-DoF (hinge or slide) joints, or a ValueError naming the model and the joint."""
        out = []
        for name in names:
            joint = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if joint < 0:
                raise ValueError(f"{self.path}: no joint {name!r}")
            if int(self.model.jnt_type[joint]) not in _SCALAR_JOINTS:
                raise ValueError(f"{self.path}: joint {name!r} is not a hinge or slide joint")
            out.append(self.model.jnt_qposadr[joint])
        return np.asarray(out, dtype=np.int64)

    def frame(self, name: str) -> tuple[str, int]:
        """``(kind, id)`` of a frame named ``kind:name`` or a bare name (site, then body, then camera)."""
        kind, _, bare = name.rpartition(":")
        kinds = [kind] if kind else list(_KINDS)
        if kind and kind not in _KINDS:
            raise ValueError(f"{self.path}: frame kind must be one of {sorted(_KINDS)}, got {name!r}")
        for k in kinds:
            index = mujoco.mj_name2id(self.model, _KINDS[k], bare)
            if index >= 0:
                return k, index
        raise ValueError(f"{self.path}: no {' or '.join(kinds)} named {bare!r}")

    def set_joints(self, addresses: np.ndarray, values: np.ndarray) -> None:
        """Write joint positions and recompute every frame pose."""
        self.data.qpos[addresses] = values
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def pose(self, frame: tuple[str, int]) -> np.ndarray:
        """World-from-frame ``(4, 4)`` of a frame from :meth:`frame`, at the last :meth:`set_joints`."""
        kind, index = frame
        if kind == "site":
            pos, mat = self.data.site_xpos[index], self.data.site_xmat[index]
        elif kind == "body":
            pos, mat = self.data.xpos[index], self.data.xmat[index]
        else:
            pos, mat = self.data.cam_xpos[index], self.data.cam_xmat[index]
        return geometry.se3(mat.reshape(3, 3), pos)
