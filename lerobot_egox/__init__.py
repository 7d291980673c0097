"""EgoX: egocentric cross-embodiment datasets, MXT+ policies and MuJoCo tasks for LeRobot.

Importing this package registers the LeRobot policy types ``mxt_plus`` and ``mxt`` and the env type ``egox``.
"""

__version__ = "0.1.0"

from lerobot_egox import envs, policies  # noqa: F401  (registration side effects)
