"""Soak test of the simulated envs: random and degenerate actions must never break an env.

    .venv/bin/python benchmarks/bench_env_soak.py                          # 10,000 random steps per embodiment
    .venv/bin/python benchmarks/bench_env_soak.py --steps 500 --embodiments xarm7 r1lite

Per embodiment (Sort, ``id``, no rendering) two runs, each on fresh episodes of the task's default length:
- ``random``: ``--steps`` steps of random finite actions. Each step takes the current state as targets and adds
  Gaussian noise (positions 0.2 m, 6D rotation columns 0.5, so not orthonormal, keypoints 5 cm); one step in ten
  instead draws every target uniformly inside the controller's bounds.
- ``degenerate``: every degenerate case on every commanded slot (all-zero action; zero, parallel, anti-parallel,
  tiny and huge 6D columns; +-1e30, +-1e300 and +-float32-max positions and keypoints; huge values outside the
  action mask), each held for 3 steps and followed by 3 valid steps.

Counted: steps, observations with a NaN or inf, MuJoCo warnings (``data.warning`` counters, summed over
episodes), exceptions by type (the env is reset after one), and the controller's fallbacks
(``info["controller_fallbacks"]``: dropped targets and abandoned IK solves).
"""

from __future__ import annotations

import argparse
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from lerobot_egox import layout
from lerobot_egox.envs.controller import MAX_KEYPOINT, MAX_POSITION
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.registration import DEFAULT_EPISODE_STEPS, EMBODIMENT_NAMES

POSITION_NOISE = 0.2  # metres
ROT6D_NOISE = 0.5
KEYPOINT_NOISE = 0.05  # metres
UNIFORM_FRACTION = 0.1  # of the random steps: every target uniform inside the bounds
HUGE = (1e30, -1e30, 1e300, -1e300, float(np.finfo(np.float32).max), -float(np.finfo(np.float32).max))
DEGENERATE_STEPS = 3  # each degenerate action is sent this many times, then the valid action as often
TASK = "sort"


@dataclass
class Tally:
    """What one run saw."""

    steps: int = 0
    nan_observations: int = 0
    mujoco_warnings: int = 0
    fallbacks: int = 0
    exceptions: Counter = field(default_factory=Counter)
    first_error: str = ""


def hold_action(obs: dict) -> np.ndarray:
    """The current state as targets: a valid action that holds the robot still."""
    action = np.zeros(layout.ACTION.size)
    for slot in layout.ACTION.slots:
        action[layout.ACTION.offsets[slot.name]] = obs["agent_pos"][layout.STATE.offsets[slot.name]]
    return action * obs["action_mask"]


def commanded(env: EgoXEnv, kind: str) -> list[slice]:
    return [
        layout.ACTION.offsets[name]
        for name in env.robot.spec.slot_sizes(layout.ACTION_KEY)
        if layout.ACTION.slot(name).kind == kind
    ]


def random_action(env: EgoXEnv, obs: dict, rng: np.random.Generator) -> np.ndarray:
    """A random finite action (see the module docstring)."""
    action = hold_action(obs)
    uniform = rng.random() < UNIFORM_FRACTION
    for pose in commanded(env, "pose"):
        if uniform:
            action[pose.start : pose.start + 3] = rng.uniform(-MAX_POSITION, MAX_POSITION, 3)
            action[pose.start + 3 : pose.stop] = rng.uniform(-1, 1, 6)
        else:
            action[pose.start : pose.start + 3] += rng.normal(0, POSITION_NOISE, 3)
            action[pose.start + 3 : pose.stop] += rng.normal(0, ROT6D_NOISE, 6)
    for keypoints in commanded(env, "keypoints"):
        size = keypoints.stop - keypoints.start
        if uniform:
            action[keypoints] = rng.uniform(-MAX_KEYPOINT, MAX_KEYPOINT, size)
        else:
            action[keypoints] += rng.normal(0, KEYPOINT_NOISE, size)
    return action * obs["action_mask"]


def degenerate_actions(env: EgoXEnv, valid: np.ndarray) -> Iterator[np.ndarray]:
    """Every degenerate case on every commanded slot, derived from the valid action ``valid``."""
    yield np.zeros(layout.ACTION.size)
    column, other = np.array([0.2, -0.7, 0.4]), np.array([0.9, 0.3, 0.1])
    rotations = (
        np.zeros(6),
        np.r_[np.zeros(3), column],
        np.r_[column, np.zeros(3)],
        np.r_[column, 3 * column],
        np.r_[column, -column],
        np.r_[column, other] * 1e-300,
        np.r_[column, other] * 1e300,
    )
    for pose in commanded(env, "pose"):
        for rotation in rotations:
            action = valid.copy()
            action[pose.start + 3 : pose.stop] = rotation
            yield action
        for value in HUGE:
            action = valid.copy()
            action[pose.start : pose.start + 3] = value
            yield action
    for keypoints in commanded(env, "keypoints"):
        for value in HUGE:
            action = valid.copy()
            action[keypoints] = value
            yield action
    outside = valid.copy()
    outside[env.robot.spec.action_mask == 0] = 1e300
    yield outside


def count_warnings(env: EgoXEnv) -> int:
    return int(sum(warning.number for warning in env.data.warning))


class Soak:
    """Steps one env, resetting it at the end of each episode and after an exception, and tallies what it sees."""

    def __init__(self, embodiment: str, seed: int) -> None:
        self.env = EgoXEnv(embodiment, TASK, "id", obs_type="agent_pos")
        self.tally = Tally()
        self.seed = seed
        self._reset()

    def _reset(self) -> None:
        if self.tally.steps:
            self.tally.mujoco_warnings += count_warnings(self.env)
            self.tally.fallbacks += self.env.controller.fallbacks
        self.obs, _ = self.env.reset(seed=self.seed)
        self.seed += 1
        self.episode_steps = 0

    def step(self, action: np.ndarray) -> None:
        self.tally.steps += 1
        try:
            self.obs, _, terminated, truncated, _ = self.env.step(action)
        except Exception as err:  # every failure is what this benchmark counts
            self.tally.exceptions[type(err).__name__] += 1
            self.tally.first_error = self.tally.first_error or f"{type(err).__name__}: {err}"
            self._reset()
            return
        self.tally.nan_observations += not np.all(np.isfinite(self.obs["agent_pos"]))
        self.episode_steps += 1
        if terminated or truncated or self.episode_steps >= DEFAULT_EPISODE_STEPS[TASK]:
            self._reset()

    def finish(self) -> Tally:
        self.tally.mujoco_warnings += count_warnings(self.env)
        self.tally.fallbacks += self.env.controller.fallbacks
        return self.tally


def soak_random(embodiment: str, steps: int, seed: int) -> Tally:
    soak, rng = Soak(embodiment, seed), np.random.default_rng(seed)
    for _ in range(steps):
        soak.step(random_action(soak.env, soak.obs, rng))
    return soak.finish()


def soak_degenerate(embodiment: str, seed: int) -> Tally:
    soak = Soak(embodiment, seed)
    valid = hold_action(soak.obs)
    for action in list(degenerate_actions(soak.env, valid)):
        for _ in range(DEGENERATE_STEPS):
            soak.step(action)
        for _ in range(DEGENERATE_STEPS):
            soak.step(hold_action(soak.obs))
    return soak.finish()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--embodiments", nargs="+", default=list(EMBODIMENT_NAMES))
    parser.add_argument("--steps", type=int, default=10_000, help="random-action steps per embodiment")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print("| embodiment | actions | steps | NaN observations | MuJoCo warnings | exceptions | fallbacks |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for embodiment in args.embodiments:
        for actions, tally in (
            ("random", soak_random(embodiment, args.steps, args.seed)),
            ("degenerate", soak_degenerate(embodiment, args.seed)),
        ):
            exceptions = ", ".join(f"{name} {n}" for name, n in tally.exceptions.items()) or "0"
            print(
                f"| {embodiment} | {actions} | {tally.steps} | {tally.nan_observations} | {tally.mujoco_warnings} "
                f"| {exceptions} | {tally.fallbacks} |",
                flush=True,
            )
            if tally.first_error:
                print(f"  first exception: {tally.first_error}", flush=True)


if __name__ == "__main__":
    main()
