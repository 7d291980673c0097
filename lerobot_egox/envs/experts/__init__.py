"""Scripted experts that solve Sort and Scoop from privileged object states, acting only through EgoX actions.

:func:`make_expert` picks the expert of an env's task; an embodiment may tune it in a module of its own name here
(``experts/<embodiment>.py`` defining ``make_expert(env, rng)``).
"""

from __future__ import annotations

import importlib

import numpy as np

from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts.base import Expert, KeyPose
from lerobot_egox.envs.experts.scoop import ScoopExpert, ToolScoopExpert
from lerobot_egox.envs.experts.sort import SortExpert

__all__ = ["Expert", "KeyPose", "ScoopExpert", "SortExpert", "ToolScoopExpert", "make_expert"]


def make_expert(env: EgoXEnv, rng: np.random.Generator) -> Expert:
    """The scripted expert for an env's task and embodiment (after ``env.reset``)."""
    name = f"{__name__}.{env.robot.spec.name}"
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as err:
        if err.name != name:
            raise
    else:
        return module.make_expert(env, rng)
    if env.task == "scoop":
        return (ToolScoopExpert if env.robot.tool_body else ScoopExpert)(env, rng)
    return SortExpert(env, rng)
