"""The lerobot versions whose internals ``lerobot_egox`` replaces with faster equivalents, and the check of them.

``fast_delta_query`` (the column-view dataset reader) and ``sparse_video_decoding`` change how LeRobot's dataset
reader fetches an item, not what it returns; each was checked item for item against these versions only, and
leaves LeRobot alone on any other.
"""

from __future__ import annotations

import logging
from importlib.metadata import version

from packaging.specifiers import SpecifierSet
from packaging.version import Version

logger = logging.getLogger(__name__)

VERIFIED_LEROBOT_VERSIONS = SpecifierSet(">=0.6.0,<0.7")
"""lerobot versions whose dataset reader the replacements were checked to reproduce item for item."""


def lerobot_version_is_verified(replacement: str) -> bool:
    """Whether the installed lerobot is one of ``VERIFIED_LEROBOT_VERSIONS``; logs that ``replacement`` is not
    installed when it is not."""
    installed = version("lerobot")
    if Version(installed) in VERIFIED_LEROBOT_VERSIONS:
        return True
    logger.info(
        "lerobot %s is not one of %s: LeRobot's own %s is kept", installed, VERIFIED_LEROBOT_VERSIONS, replacement
    )
    return False
