"""One scripted-expert episode in an env, step by step: what ``egox-collect``, the snapshots, the benchmarks and the
tests all run."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts import make_expert
from lerobot_egox.envs.registration import simulated_task


@dataclass(frozen=True)
class Transition:
    """One control step: the observation the expert acted on, its EgoX action, and the env's answer."""

    observation: dict
    action: np.ndarray
    next_observation: dict
    info: dict
    terminated: bool


def expert_rollout(
    env: EgoXEnv, seed: int, max_steps: int | None = None, frames_after_success: int = 0
) -> Iterator[Transition]:
    """Reset ``env`` with ``seed``, make its expert with a generator seeded ``seed``, and yield one transition per
    step until the task is solved or ``max_steps`` steps (default: the task's episode length) have run.

    With ``frames_after_success``, the rollout goes on after the first solved step while the expert is still
    finishing its plan (a release and lift: success is read the moment the hand lets go), for at most that many more
    steps: a demo that stopped at the first solved step would show the last motion of the task for two or three frames.
    """
    observation, _ = env.reset(seed=seed)
    expert = make_expert(env, np.random.default_rng(seed))
    steps_after_success: int | None = None
    for _ in range(max_steps or simulated_task(env.task).episode_steps):
        action = expert.act()
        next_observation, _, terminated, _, info = env.step(action)
        yield Transition(observation, action, next_observation, info, terminated)
        if steps_after_success is not None:
            steps_after_success += 1
        elif terminated:
            steps_after_success = 0
        if steps_after_success is not None and (steps_after_success >= frames_after_success or expert.done):
            return
        observation = next_observation


def final_info(env: EgoXEnv, seed: int, max_steps: int | None = None) -> dict:
    """The env's ``info`` after a whole expert episode (:func:`expert_rollout`)."""
    info: dict = {}
    for transition in expert_rollout(env, seed, max_steps):
        info = transition.info
    return info
