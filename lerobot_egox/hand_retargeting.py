"""Human fingertips -> a robot hand's joint angles, so that human episodes carry that hand's ``ee_joints``.

For a robot hand of the registry (:data:`RETARGET_HANDS`: G1's Inspire-like hands, xArm7's LEAP-like hand), a
:class:`HandRetargeter` turns a human episode's fingertips (in the wrist frame, per side) into the hand's joint
angles, frame by frame:

- **alignment**: human fingertip ``k`` at ``p`` (the human hand frame: x toward the fingers, z out of the palm)
  becomes the robot-hand target ``offset[k] + scale * mirror * p``; one scale and a per-fingertip offset are
  fitted once per hand by least squares so that the simulated human hand's open and closed postures land on the
  robot hand's open and closed postures (``mirror`` flips y when the robot hand's fingers run across the palm the
  other way round);
- **solver**: a bounded nonlinear least squares (``scipy.optimize.least_squares``, trust-region reflective) on the
  robot hand's forward kinematics (the simulator's, through :class:`~lerobot_egox.envs.controller.Controller`, so
  the hand's mimic joints follow their leaders): Huber loss on the valid fingertips' position errors, joint
  limits as bounds, and a temporal term ``TEMPORAL_WEIGHT * (q - q_prev)`` that steadies joints the fingertips
  hardly move;
- **warm start**: each frame starts from the previous frame's solution (the first from the open posture);
- **temporal smoothing**: the solved angles of each joint go through a zero-phase low-pass filter (Butterworth,
  :data:`SMOOTHING_CUTOFF`, forward and backward: no lag) over every run of frames where the joint is valid;
- **coupled joints**: besides the robot's own mimic joints, :data:`RETARGET_COUPLINGS` ties joints that
  fingertip positions cannot tell apart (the LEAP hand's distal joints follow the middle ones), so that the
  joint angles are determined by the fingertips;
- **validity**: a joint is valid in a frame when every fingertip it moves is valid there; fingertips that are
  not valid do not enter the fit, and their joints hold their previous angles.

The result fills the ``ee_joints`` slot in the order of the robot embodiment's ``ee_joint_names`` (see
docs/data_contract.md, "Retargeted hand joints").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np
from scipy.optimize import least_squares
from scipy.signal import butter, filtfilt

from lerobot_egox import layout
from lerobot_egox.embodiments import EMBODIMENTS, HUMAN, RETARGET_HANDS, get_embodiment

RESIDUAL_UNIT = 1e-3  # metres: the solver's residuals are in millimetres, so its tolerances suit hand sizes
TEMPORAL_WEIGHT = 1.0  # millimetres of fingertip error that one radian of joint motion between frames costs
SMOOTHING_CUTOFF = 4.0  # Hz at the EgoX frame rate: finger motions of a quarter second pass, tracking jitter not
SMOOTHING_ORDER = 2  # of the Butterworth filter, applied forward and backward
HUBER_SCALE = 10.0  # millimetres: fingertip errors beyond this count linearly, not quadratically (outliers)
MAX_SOLVER_STEPS = 50  # function evaluations per frame and joint: a bound on a solve that stalls
SOLVER_TOLERANCE = 1e-8  # relative change of cost, step and gradient at which the solver stops
# The LEAP-like hand's open and closed postures bend the distal joint 5/9 as far as the middle one (pip 0.35 ->
# dip 0.2, pip 0.9 -> dip 0.5; thumb mcp -> ipl alike); a fingertip alone cannot tell the two apart.
DIP_PER_PIP = 5.0 / 9.0
# Joints the retargeting ties to a leader although the robot moves them independently:
# hand -> (follower, leader, ratio, offset) with q_follower = offset + ratio * q_leader.
RETARGET_COUPLINGS: dict[str, tuple[tuple[str, str, float, float], ...]] = {
    "xarm7": (
        *((f"{finger}_dip", f"{finger}_pip", DIP_PER_PIP, 0.0) for finger in ("index", "middle", "ring")),
        ("thumb_ipl", "thumb_mcp", DIP_PER_PIP, 0.0),
    ),
    "g1": (),
}


@dataclass(frozen=True)
class HandAlignment:
    """Human fingertips -> robot fingertip targets: ``offset[k] + scale * mirror * p`` for fingertip ``k``."""

    scale: float
    offset: np.ndarray  # (K, 3) metres, per fingertip
    mirror: np.ndarray  # (3,) +1 or -1 per axis

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Targets (..., K, 3) for human fingertips (..., K, 3)."""
        return self.offset + self.scale * self.mirror * points

    def invert(self, points: np.ndarray) -> np.ndarray:
        """The human fingertips (..., K, 3) that :meth:`apply` takes onto ``points``."""
        return (points - self.offset) / (self.scale * self.mirror)


def fit_alignment(human: np.ndarray, robot: np.ndarray, mirror: np.ndarray) -> HandAlignment:
    """The least-squares scale and per-fingertip offsets taking ``human`` (P, K, 3) onto ``robot`` (P, K, 3), the
    same K fingertips in P postures, after ``mirror``."""
    h = human * mirror
    hc, rc = h - h.mean(0), robot - robot.mean(0)
    scale = float(np.sum(hc * rc) / np.sum(hc * hc))
    return HandAlignment(scale=scale, offset=robot.mean(0) - scale * h.mean(0), mirror=mirror)


def human_postures(side: str) -> np.ndarray:
    """(2, 5, 3) fingertips of the simulated human hand of ``side`` in its open and closed postures (hand frame)."""
    from lerobot_egox.envs.controller import Controller
    from lerobot_egox.envs.registration import simulated_embodiment
    from lerobot_egox.envs.scene import kinematic_model

    robot = simulated_embodiment(HUMAN).robot
    effector, controller = robot.effector(side), Controller(robot, kinematic_model(HUMAN))
    postures = (effector.open_posture, effector.closed_posture)
    return np.stack([controller.keypoints(effector, np.asarray(p, dtype=np.float64)) for p in postures])


class SideRetargeter:
    """Retargeting onto one robot hand (one side of one embodiment); see the module docstring."""

    def __init__(
        self, hand: str, side: str, temporal_weight: float = TEMPORAL_WEIGHT, cutoff: float | None = SMOOTHING_CUTOFF
    ) -> None:
        from lerobot_egox.envs.controller import Controller
        from lerobot_egox.envs.registration import simulated_embodiment
        from lerobot_egox.envs.scene import kinematic_model

        robot = simulated_embodiment(hand).robot
        self.hand, self.side, self.temporal_weight = hand, side, temporal_weight
        self._filter = None if cutoff is None else butter(SMOOTHING_ORDER, cutoff, fs=layout.FPS)
        self.effector = robot.effector(side)
        self.controller = Controller(robot, kinematic_model(hand))
        self.joint_names = self.effector.ee_joints
        kin = self.controller.kin
        ranges = np.array([kin.jnt_range[kin.joint(j).id] for j in self.joint_names])
        index = {j: i for i, j in enumerate(self.joint_names)}
        followers = {f: (index[lead], ratio, offset) for f, lead, ratio, offset in RETARGET_COUPLINGS[hand]}
        self.leaders = np.array([i for i, j in enumerate(self.joint_names) if j not in followers])
        self._followers = [(index[f], lead, ratio, offset) for f, (lead, ratio, offset) in followers.items()]
        lower, upper = ranges[:, 0].copy(), ranges[:, 1].copy()
        for follower, lead, ratio, offset in self._followers:  # a follower's range limits its leader's
            lo, hi = sorted(((ranges[follower, 0] - offset) / ratio, (ranges[follower, 1] - offset) / ratio))
            lower[lead], upper[lead] = max(lower[lead], lo), min(upper[lead], hi)
        self.lower, self.upper = lower[self.leaders], upper[self.leaders]
        # Robot keypoints are the human fingertips of the same name (xArm7's hand has no little finger).
        human_names = EMBODIMENTS[HUMAN].keypoint_names
        self.fingertips = np.array([human_names.index(name) for name in get_embodiment(hand).keypoint_names])
        self.moves = self._moved_keypoints(kin)
        self._dofs = self._joint_dofs(kin, index)
        self._sites = [kin.site(site).id for site in self.effector.keypoint_sites]
        self.open_posture = np.asarray(self.effector.open_posture, dtype=np.float64)
        self.rest = self.expand(np.clip(self.open_posture[self.leaders], self.lower, self.upper))
        self.alignment = self._fit_alignment()

    def _joint_dofs(self, kin: mujoco.MjModel, index: dict[str, int]) -> np.ndarray:
        """(nv, leaders): the model's joint velocities per unit velocity of each leader joint, through the robot's
        mimic joints and the retargeting couplings."""
        dofs = np.zeros((kin.nv, len(self.joint_names)))
        for j, joint in enumerate(self.joint_names):
            dofs[kin.jnt_dofadr[kin.joint(joint).id], j] = 1.0
        for follower, leader, ratio, _ in self.effector.coupled:
            dofs[kin.jnt_dofadr[kin.joint(follower).id], index[leader]] = ratio
        for follower, lead, ratio, _ in self._followers:
            dofs[:, lead] += ratio * dofs[:, follower]
        return dofs[:, self.leaders]

    def _moved_keypoints(self, kin: mujoco.MjModel) -> np.ndarray:
        """(joints, keypoints) bool: which fingertips each joint (with its retargeting followers) moves."""
        moves = np.zeros((len(self.joint_names), len(self.effector.keypoint_sites)), dtype=bool)
        for j, joint in enumerate(self.joint_names):
            body = kin.jnt_bodyid[kin.joint(joint).id]
            for k, site in enumerate(self.effector.keypoint_sites):
                ancestor = kin.site_bodyid[kin.site(site).id]
                while ancestor not in (body, 0):
                    ancestor = kin.body_parentid[ancestor]
                moves[j, k] = ancestor == body
        for follower, lead, _, _ in self._followers:
            moves[lead] |= moves[follower]
        return moves

    def _fit_alignment(self) -> HandAlignment:
        """Fit the human-to-robot alignment on the open and closed postures of the simulated hands."""
        human = human_postures(self.side)[:, self.fingertips]
        robot = np.stack([self.keypoints_at(self.open_posture), self.keypoints_at(self.effector.closed_posture)])
        # Mirror y when the fingers run across the palm the other way (first finger minus last one, along y).
        across = np.sign(human[0, 1, 1] - human[0, -1, 1]) * np.sign(robot[0, 1, 1] - robot[0, -1, 1])
        return fit_alignment(human, robot, np.array([1.0, across, 1.0]))

    def expand(self, leaders: np.ndarray) -> np.ndarray:
        """Every hand joint's angle from the leader joints' angles (retargeting followers follow)."""
        q = np.zeros(len(self.joint_names))
        q[self.leaders] = leaders
        for follower, lead, ratio, offset in self._followers:
            q[follower] = offset + ratio * q[lead]
        return q

    def keypoints_at(self, q: np.ndarray) -> np.ndarray:
        """The robot hand's keypoints (K, 3) in its EE frame for joint angles ``q`` (all hand joints)."""
        return self.controller.keypoints(self.effector, np.asarray(q, dtype=np.float64))

    def keypoint_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The keypoints (K, 3) at joint angles ``q`` and their derivative (K, 3, leaders) with respect to the
        leader joints, in the EE frame (which the hand's joints do not move)."""
        keypoints = self.keypoints_at(q)  # leaves the controller's kinematic data at q
        kin, data = self.controller.kin, self.controller.kin_data
        rot = data.site(self.effector.ee_site).xmat.reshape(3, 3)
        jacp = np.zeros((3, kin.nv))
        rows = []
        for site in self._sites:
            mujoco.mj_jacSite(kin, data, jacp, None, site)
            rows.append(rot.T @ jacp @ self._dofs)
        return keypoints, np.stack(rows)

    def solve(self, targets: np.ndarray, valid: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
        """Joint angles (all hand joints) whose keypoints best reach ``targets`` (K, 3, robot frame) where
        ``valid`` (K,), warm-started at and smoothed toward ``previous`` (None: start from the open posture)."""
        x0 = (self.rest if previous is None else previous)[self.leaders]
        if not valid.any():
            return self.expand(x0)
        weight = 0.0 if previous is None else self.temporal_weight
        smoothing = weight * np.eye(len(x0))
        cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

        def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if x.tobytes() not in cache:
                cache.clear()
                cache[x.tobytes()] = self.keypoint_jacobian(self.expand(x))
            return cache[x.tobytes()]

        def residuals(x: np.ndarray) -> np.ndarray:
            error = (evaluate(x)[0] - targets)[valid].reshape(-1) / RESIDUAL_UNIT
            return np.concatenate([error, weight * (x - x0)])

        def jacobian(x: np.ndarray) -> np.ndarray:
            return np.vstack([evaluate(x)[1][valid].reshape(-1, len(x)) / RESIDUAL_UNIT, smoothing])

        result = least_squares(
            residuals,
            x0,
            jac=jacobian,
            bounds=(self.lower, self.upper),
            method="trf",
            loss="huber",
            f_scale=HUBER_SCALE,
            max_nfev=MAX_SOLVER_STEPS * len(x0),
            ftol=SOLVER_TOLERANCE,
            xtol=SOLVER_TOLERANCE,
            gtol=SOLVER_TOLERANCE,
        )
        return self.expand(result.x)

    def retarget(self, fingertips: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint angles (N, joints) and their validity (N, joints) for human ``fingertips`` (N, 5, 3, in the wrist
        frame) valid where ``valid`` (N, 5), solved frame after frame."""
        targets = self.alignment.apply(fingertips[:, self.fingertips])
        tips_valid = np.asarray(valid, dtype=bool)[:, self.fingertips]
        angles = np.zeros((len(targets), len(self.joint_names)))
        previous = None
        for t in range(len(targets)):
            if tips_valid[t].any():
                previous = self.solve(targets[t], tips_valid[t], previous)
            angles[t] = self.rest if previous is None else previous
        joint_valid = (~self.moves[None] | tips_valid[:, None, :]).all(-1)
        if self._filter is not None:
            angles = np.array(
                [self.expand(x) for x in self._smooth(angles[:, self.leaders], joint_valid[:, self.leaders])]
            )
        return angles, joint_valid

    def _smooth(self, leaders: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Leader angles (N, leaders) low-pass filtered forward and backward over each joint's valid runs (runs too
        short for the filter's padding stay as they are), kept inside the joint limits."""
        b, a = self._filter
        padding = 3 * max(len(a), len(b))
        out = leaders.copy()
        for j in range(leaders.shape[1]):
            edges = np.flatnonzero(np.diff(np.r_[0, valid[:, j].astype(int), 0]))
            for start, stop in zip(edges[::2], edges[1::2], strict=True):
                if stop - start > padding:
                    out[start:stop, j] = filtfilt(b, a, leaders[start:stop, j], padlen=padding)
        return np.clip(out, self.lower, self.upper)


class HandRetargeter:
    """Retargeting of a human episode's hands onto the hands of one robot embodiment (``hand`` in
    :data:`RETARGET_HANDS`): each side the robot has, from the human hand of the same side."""

    def __init__(self, hand: str) -> None:
        if hand not in RETARGET_HANDS:
            raise ValueError(f"cannot retarget to {hand!r}; robot hands: {list(RETARGET_HANDS)}")
        self.hand = hand
        self.spec = get_embodiment(hand)
        self.sides = {side: SideRetargeter(hand, side) for side in self.spec.sides}
        self.slot_index = {
            side: np.array([self.spec.ee_joint_names.index(name) for name in side_retargeter.joint_names])
            for side, side_retargeter in self.sides.items()
        }

    @property
    def joint_names(self) -> tuple[str, ...]:
        """What the leading dimensions of the ``ee_joints`` slot hold: the robot's ``ee_joint_names``."""
        return self.spec.ee_joint_names

    def retarget_episode(
        self, fingertips: dict[str, np.ndarray], valid: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``ee_joints`` slot values (N, EE_JOINT_DIM) and their validity (N, EE_JOINT_DIM) bool for human
        ``fingertips[side]`` (N, 5, 3, wrist frame) valid where ``valid[side]`` (N, 5); a side absent from
        ``fingertips`` (never tracked) stays invalid."""
        num_frames = len(next(iter(fingertips.values())))
        values = np.zeros((num_frames, layout.EE_JOINT_DIM))
        ok = np.zeros((num_frames, layout.EE_JOINT_DIM), dtype=bool)
        for side, retargeter in self.sides.items():
            if side in fingertips:
                angles, angles_ok = retargeter.retarget(fingertips[side], valid[side])
                values[:, self.slot_index[side]] = np.where(angles_ok, angles, 0.0)
                ok[:, self.slot_index[side]] = angles_ok
        return values, ok


@cache
def hand_retargeter(hand: str) -> HandRetargeter:
    """The :class:`HandRetargeter` of ``hand``, built once per process (it keeps no state between episodes)."""
    return HandRetargeter(hand)


def retarget_settings(hand: str | None) -> dict:
    """What a conversion records in ``meta/egox.json`` about retargeting (nothing without ``hand``): the robot and
    the names of the ``ee_joints`` dimensions it fills."""
    if hand is None:
        return {}
    return {"retarget_hand": hand, "retarget_ee_joint_names": list(get_embodiment(hand).ee_joint_names)}
