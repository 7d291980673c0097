"""EgoX: egocentric cross-embodiment datasets, MXT+ policies and MuJoCo tasks for LeRobot.

Importing this package registers the LeRobot policy types ``mxt_plus`` and ``mxt`` and the env type ``egox``, has
LeRobot decode videos with pyav, without its torchcodec error page, where torchcodec cannot load, and makes
``LeRobotDataset`` answer delta-timestamp queries one column at a time (``lerobot_egox.fast_delta_query``) and
decode with pyav only the video frames an item asks for (``lerobot_egox.sparse_video_decoding``); both return
LeRobot's own items.
"""

__version__ = "0.1.0"

from lerobot_egox.video_backend import use_pyav_when_torchcodec_cannot_load

use_pyav_when_torchcodec_cannot_load()

from lerobot_egox import envs, fast_delta_query, policies, sparse_video_decoding  # noqa: E402, F401  (registration)

fast_delta_query.install()
sparse_video_decoding.install()

DISTRIBUTION = "lerobot_policy_egox"  # what `pip install` takes: [project] name in pyproject.toml
