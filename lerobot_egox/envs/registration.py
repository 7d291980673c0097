"""Names of the simulated embodiments, tasks and variants, and their Gymnasium ids (cheap to import)."""

from __future__ import annotations

import gymnasium as gym

TASK_NAMES: tuple[str, ...] = ("sort", "scoop")
# Simulated embodiments and the tasks each one has.
SIMULATED: dict[str, tuple[str, ...]] = {
    "human": ("sort", "scoop"),
    "g1": ("sort", "scoop"),
    "r1lite": ("sort", "scoop"),
    "xarm7": ("sort", "scoop"),
    "locoman": ("sort", "scoop"),
    "z1": ("sort", "scoop"),
}
EMBODIMENT_NAMES: tuple[str, ...] = tuple(SIMULATED)
VARIANTS: tuple[str, ...] = ("id", "ood")
DEFAULT_EPISODE_STEPS = {"sort": 400, "scoop": 450}  # at layout.FPS (15 Hz): about 27 s and 30 s
ENTRY_POINT = "lerobot_egox.envs.egox_env:EgoXEnv"


def gym_id(embodiment: str, task: str, variant: str) -> str:
    """The registered Gymnasium id, e.g. ``egox/xarm7-sort-id-v0``."""
    return f"egox/{embodiment}-{task}-{variant}-v0"


def register_all() -> None:
    """Register every (embodiment, task, variant) with Gymnasium; idempotent."""
    for embodiment, tasks in SIMULATED.items():
        for task in tasks:
            for variant in VARIANTS:
                env_id = gym_id(embodiment, task, variant)
                if env_id not in gym.registry:
                    gym.register(
                        env_id,
                        entry_point=ENTRY_POINT,
                        max_episode_steps=DEFAULT_EPISODE_STEPS[task],
                        kwargs={"embodiment": embodiment, "task": task, "variant": variant},
                    )
