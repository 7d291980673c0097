"""EgoX MuJoCo simulation: embodiments, Sort and Scoop tasks, controllers, experts, the LeRobot env config.

Importing this package registers the built-in embodiments and tasks (:mod:`lerobot_egox.envs.registration`: their
MJCF is compiled once to check its names), their Gymnasium ids and the LeRobot env type ``egox``; the full models
are built when an env is made. Offscreen rendering defaults to EGL (``MUJOCO_GL=egl``) unless set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_egox.envs.configuration_egox import EgoXEnvConfig

__all__ = ["EgoXEnvConfig"]
