"""EgoX MuJoCo simulation: embodiments, Sort and Scoop tasks, controllers, experts, the LeRobot env config.

Importing this package is cheap: it registers the Gymnasium ids and the LeRobot env type ``egox``; MuJoCo models
are built lazily when an env is made. Offscreen rendering defaults to EGL (``MUJOCO_GL=egl``) unless set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_egox.envs.configuration_egox import EgoXEnvConfig
from lerobot_egox.envs.registration import register_all

register_all()

__all__ = ["EgoXEnvConfig"]
