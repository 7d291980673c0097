"""Scripted experts that solve the tasks from privileged object states, acting only through EgoX actions.

:func:`make_expert` picks the expert the registry (:mod:`lerobot_egox.envs.registration`) gives an env's
embodiment and task: the embodiment's tuned one (``EXPERTS`` in ``experts/<embodiment>.py``) or the task's default.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lerobot_egox.envs.experts.base import Expert, KeyPose
from lerobot_egox.envs.experts.scoop import ScoopExpert, ToolScoopExpert, scoop_expert
from lerobot_egox.envs.experts.sort import SortExpert

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv

__all__ = ["Expert", "KeyPose", "ScoopExpert", "SortExpert", "ToolScoopExpert", "make_expert", "scoop_expert"]


def make_expert(env: EgoXEnv, rng: np.random.Generator) -> Expert:
    """The scripted expert for an env's task and embodiment (after ``env.reset``); ValueError if it has none."""
    from lerobot_egox.envs.registration import expert_factory

    return expert_factory(env.robot.spec.name, env.task)(env, rng)
