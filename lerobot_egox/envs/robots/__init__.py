"""One module per simulated embodiment; :func:`build_robot` returns its :class:`~lerobot_egox.envs.robot.RobotModel`."""

from __future__ import annotations

import importlib
from functools import cache

from lerobot_egox.envs.robot import RobotModel


@cache
def build_robot(embodiment: str) -> RobotModel:
    """The robot model of an embodiment (imported lazily, built once per process)."""
    from lerobot_egox.envs.registration import EMBODIMENT_NAMES

    if embodiment not in EMBODIMENT_NAMES:
        raise ValueError(f"no simulated embodiment {embodiment!r}; simulated: {list(EMBODIMENT_NAMES)}")
    return importlib.import_module(f"lerobot_egox.envs.robots.{embodiment}").build()
