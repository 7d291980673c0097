"""The low-level controller: EgoX action targets (body pose, EE poses in F_u, EE link keypoints) -> actuator
set-points.

Arms (and the body joints: base, trunk, torso, head) follow their targets through one differential-IK problem
with mink on the robot-only kinematic model; hands and grippers follow keypoint targets by damped least-squares
retargeting of their joints on the same model. Slots the embodiment does not have (its structural action mask)
are ignored.

Frames. EE pose targets are in the current F_u (as EE poses are in the state, and as the converters write the next
frame's EE pose). For an embodiment with a body-pose action, the action's body pose is the target of F_u relative
to F_u at the episode start.

Robustness. Every action passes one sanitising step (:meth:`Controller.sanitise`) before it reaches the IK, so no
finite action can break the controller (a NaN IK state, NaN set-points, a MuJoCo instability):

- a NaN or inf in a commanded slot (inside the embodiment's structural action mask) raises ``ValueError`` naming
  the dimensions; values outside the mask are ignored, whatever they are;
- a target that no end effector could mean is *dropped*, and its end effector (or the body) keeps its last valid
  target (after a reset: where it is): a pose target with a position coordinate beyond +-:data:`MAX_POSITION` (in
  F_u) or a degenerate 6D rotation (:func:`lerobot_egox.geometry.rot6d_is_degenerate`: zero, parallel, tiny or
  huge columns), a keypoint target with a coordinate beyond +-:data:`MAX_KEYPOINT` (in the EE frame). The
  experts' targets lie well inside. Dropping rather than clamping keeps a far-out target from flinging the arm to
  the edge of its reach;
- an IK solve that fails (the QP has no solution, or its result is not finite) is abandoned: the IK configuration
  and the arm and body joint targets stay where they were (a last guard: the bounds keep such targets out).

:attr:`Controller.fallbacks` counts the dropped targets and abandoned solves since the last reset, so a policy that
sends garbage shows up (the env reports it in ``info["controller_fallbacks"]``). Targets inside the bounds are
followed as sent: a wild one can still fold an arm into a posture from which the differential IK (local, without
self-collision avoidance) does not reach every later target.
"""

from __future__ import annotations

from typing import NamedTuple

import mink
import mujoco
import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.envs.robot import EndEffector, RobotModel
from lerobot_egox.envs.scene import kinematic_model

IK_ITERATIONS = 3
RETARGET_ITERATIONS = 6
RETARGET_DAMPING = 2e-4
POSTURE_COST = 1e-2  # a light pull toward the reset posture, for every joint ...
HELD_COST = 1e2  # ... and a strong one for the robot's held joints, which the IK then leaves in place
MAX_POSITION = 2.0  # metres, per coordinate of a pose target (in F_u); the experts stay within 0.9 m
MAX_KEYPOINT = 0.5  # metres, per coordinate of a keypoint target (in the EE frame); the experts stay within 0.14 m


def slot_bounds(name: str) -> np.ndarray:
    """Per-dimension bound on the absolute value of an action slot's valid targets (rotations: no bound here)."""
    slot = layout.ACTION.slot(name)
    if slot.kind == "pose":
        return np.r_[np.full(3, MAX_POSITION), np.full(slot.size - 3, np.inf)]
    return np.full(slot.size, MAX_KEYPOINT)


class SanitisedAction(NamedTuple):
    """An action after :meth:`Controller.sanitise`."""

    slots: dict[str, np.ndarray]  # every action slot, finite; 0 outside the structural action mask
    dropped: frozenset[str]  # commanded slots whose target is out of bounds or degenerate: not followed


class Controller:
    """Turns EgoX actions into position set-points for every actuator of a robot in ``model``."""

    def __init__(self, robot: RobotModel, model: mujoco.MjModel) -> None:
        self.robot = robot
        self.kin = kinematic_model(robot.spec.name)
        self.kin_data = mujoco.MjData(self.kin)
        self.configuration = mink.Configuration(self.kin)
        self.frame_tasks = {
            ee.side: mink.FrameTask(ee.ee_site, "site", position_cost=1.0, orientation_cost=0.3, lm_damping=1e-2)
            for ee in robot.end_effectors
        }
        cost = np.full(self.kin.nv, POSTURE_COST)
        for joint in robot.held_joints:
            cost[self.kin.jnt_dofadr[self.kin.joint(joint).id]] = HELD_COST
        self.posture = mink.PostureTask(self.kin, cost=cost)
        self.body_task = None
        if robot.body_frame and robot.spec.body_pose_action:
            self.body_task = mink.FrameTask(robot.body_frame, "body", position_cost=1.0, orientation_cost=1.0)
        self._fu_from_body = np.eye(4)
        self.limits = [mink.ConfigurationLimit(self.kin)]
        joints = robot.actuated_joints
        self._kin_qadr = np.array([self.kin.jnt_qposadr[self.kin.joint(j).id] for j in joints])
        self._qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in joints])
        self._actuator = np.array([model.actuator(j).id for j in joints])
        self._index = {j: i for i, j in enumerate(joints)}
        self.targets = np.zeros(len(joints))
        self.fallbacks = 0
        self._commanded = robot.spec.action_mask.astype(bool)
        self._sizes = robot.spec.slot_sizes(layout.ACTION_KEY)
        self._bounds = {name: slot_bounds(name) for name in self._sizes}
        self._pose_slots = [name for name in self._sizes if layout.ACTION.slot(name).kind == "pose"]
        self._retarget = {ee.side: self._retarget_kinematics(ee) for ee in robot.end_effectors if ee.ee_joints}

    def _retarget_kinematics(self, ee: EndEffector) -> dict[str, np.ndarray]:
        """What the retargeting of one EE reads from the kinematic model: joint addresses, limits, and the map
        from leader joint velocities to all EE joint velocities (coupled joints fold into their leaders)."""
        kin = self.kin
        ids = [kin.joint(j).id for j in ee.ee_joints]
        dofs = kin.jnt_dofadr[ids]
        chain = np.zeros((kin.nv, len(ids)))
        chain[dofs, np.arange(len(ids))] = 1.0
        leader = {j: i for i, j in enumerate(ee.ee_joints)}
        followers = []
        for coupling in ee.coupled:
            chain[kin.jnt_dofadr[kin.joint(coupling.follower).id], leader[coupling.leader]] = coupling.ratio
            followers.append((kin.jnt_qposadr[kin.joint(coupling.follower).id], leader[coupling.leader], coupling))
        return {
            "qpos": kin.jnt_qposadr[ids],
            "lo": kin.jnt_range[ids, 0],
            "hi": kin.jnt_range[ids, 1],
            "chain": chain,
            "followers": followers,
            "sites": [kin.site(site).id for site in ee.keypoint_sites],
        }

    def joint_index(self, joints: tuple[str, ...]) -> np.ndarray:
        return np.array([self._index[j] for j in joints], dtype=int)

    def reset(self, data: mujoco.MjData, world_from_fu: np.ndarray) -> None:
        """Start from the measured joint positions of the simulated robot and its current F_u."""
        q = self.kin.qpos0.copy()
        q[self._kin_qadr] = data.qpos[self._qadr]
        self.configuration.update(q)
        self.posture.set_target(q)
        self.targets = data.qpos[self._qadr].copy()
        self.fallbacks = 0
        for task in self.frame_tasks.values():
            task.set_target_from_configuration(self.configuration)
        if self.body_task is not None:
            self.body_task.set_target_from_configuration(self.configuration)
            world_from_body = self.body_task.transform_target_to_world
            self._fu_from_body = geometry.se3_inverse(world_from_fu) @ world_from_body.as_matrix()

    def apply(self, targets: np.ndarray, data: mujoco.MjData) -> None:
        """Write joint set-points to the actuators."""
        data.ctrl[self._actuator] = targets

    def sanitise(self, action: np.ndarray) -> SanitisedAction:
        """An EgoX ``action`` checked for the IK and the retargeting (see the module docstring).

        Raises ``ValueError`` for a wrong shape or a NaN/inf in a commanded slot; zeroes the dimensions outside the
        structural action mask; lists the commanded slots whose target is out of bounds or degenerate.
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (layout.ACTION.size,):
            raise ValueError(f"action must have shape ({layout.ACTION.size},), got {action.shape}")
        bad = self._commanded & ~np.isfinite(action)
        if bad.any():
            names = [layout.ACTION.names[i] for i in np.flatnonzero(bad)]
            raise ValueError(
                f"action has NaN or inf in {len(names)} commanded dimension(s) of {self.robot.spec.name}: "
                f"{', '.join(names)}; send finite targets there (dimensions outside the action mask are ignored)"
            )
        slots = layout.ACTION.split(np.where(self._commanded, action, 0.0))
        dropped = frozenset(
            [name for name, bound in self._bounds.items() if np.any(np.abs(slots[name]) > bound)]
            + [name for name in self._pose_slots if geometry.rot6d_is_degenerate(slots[name][3:])]
        )
        return SanitisedAction(slots, dropped)

    def command(self, action: np.ndarray, world_from_fu: np.ndarray, world_from_fu0: np.ndarray) -> np.ndarray:
        """Joint set-points (in :attr:`RobotModel.actuated_joints` order) for an EgoX ``action`` vector, given the
        current F_u and F_u at the episode start (world frames). Out-of-bounds or degenerate targets are dropped
        and a failed IK solve abandoned, as the module docstring says."""
        slots, dropped = self.sanitise(action)
        self.fallbacks += len(dropped)
        sizes = self._sizes
        tasks = [self.posture]
        if self.body_task is not None:
            if "body_pose" not in dropped:
                pose = geometry.transform_from_pose9(slots["body_pose"])
                self.body_task.set_target(mink.SE3.from_matrix(world_from_fu0 @ pose @ self._fu_from_body))
            tasks.append(self.body_task)
        for ee in self.robot.end_effectors:
            name = f"{ee.side}_ee_pose"
            if name in sizes:
                if name not in dropped:
                    target = world_from_fu @ geometry.transform_from_pose9(slots[name])
                    self.frame_tasks[ee.side].set_target(mink.SE3.from_matrix(target))
                tasks.append(self.frame_tasks[ee.side])
        if not self._solve_ik(tasks):
            self.fallbacks += 1
        targets = self.configuration.q[self._kin_qadr].copy()
        for ee in self.robot.end_effectors:
            name = f"{ee.side}_ee_keypoints"
            if ee.ee_joints and name in sizes:
                idx = self.joint_index(ee.ee_joints)
                if name in dropped:
                    targets[idx] = self.targets[idx]
                else:
                    keypoints = slots[name][: sizes[name]].reshape(-1, 3)
                    targets[idx] = self.retarget(ee, keypoints, self.targets[idx])
        self.targets = targets
        return targets

    def _solve_ik(self, tasks: list[mink.Task]) -> bool:
        """Move the IK configuration toward the tasks' targets. A failed solve (no QP solution, or a result that
        is not finite) leaves the configuration as it was and returns False."""
        start = self.configuration.q.copy()
        dt = 1.0 / layout.FPS
        try:
            for _ in range(IK_ITERATIONS):
                velocity = mink.solve_ik(self.configuration, tasks, dt, solver="daqp", damping=1e-3, limits=self.limits)
                self.configuration.integrate_inplace(velocity, dt)
        except mink.NoSolutionFound:
            solved = False
        else:
            solved = bool(np.all(np.isfinite(self.configuration.q)))
        if not solved:
            self.configuration.update(start)
        return solved

    def keypoints(self, ee: EndEffector, ee_q: np.ndarray) -> np.ndarray:
        """EE link keypoints (K, 3) in the EE frame for EE joint angles ``ee_q`` (forward kinematics)."""
        self._set_ee(ee, ee_q)
        return self._keypoints_in_ee(ee)

    def retarget(self, ee: EndEffector, keypoints: np.ndarray, q_prev: np.ndarray) -> np.ndarray:
        """EE joint angles whose keypoints best match ``keypoints`` (K, 3), warm-started at ``q_prev``."""
        kin = self._retarget[ee.side]
        q = np.clip(q_prev.astype(np.float64), kin["lo"], kin["hi"])
        jac = np.zeros((3, self.kin.nv))
        for _ in range(RETARGET_ITERATIONS):
            self._set_ee(ee, q)
            rot = self.kin_data.site(ee.ee_site).xmat.reshape(3, 3)
            err = (keypoints - self._keypoints_in_ee(ee)).reshape(-1)
            rows = []
            for site in kin["sites"]:
                mujoco.mj_jacSite(self.kin, self.kin_data, jac, None, site)
                rows.append(rot.T @ jac @ kin["chain"])
            j = np.vstack(rows)
            step = np.linalg.solve(j.T @ j + RETARGET_DAMPING * np.eye(len(q)), j.T @ err)
            q = np.clip(q + step, kin["lo"], kin["hi"])
        return q

    def _set_ee(self, ee: EndEffector, ee_q: np.ndarray) -> None:
        kin = self._retarget[ee.side]
        qpos = self.configuration.q.copy()
        qpos[kin["qpos"]] = ee_q
        for address, leader, coupling in kin["followers"]:
            qpos[address] = coupling.follower_position(ee_q[leader])
        self.kin_data.qpos[:] = qpos
        mujoco.mj_kinematics(self.kin, self.kin_data)
        mujoco.mj_comPos(self.kin, self.kin_data)

    def _keypoints_in_ee(self, ee: EndEffector) -> np.ndarray:
        site = self.kin_data.site(ee.ee_site)
        rot, origin = site.xmat.reshape(3, 3), site.xpos
        return np.stack([rot.T @ (self.kin_data.site(s).xpos - origin) for s in ee.keypoint_sites])
