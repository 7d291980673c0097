"""Choosing LeRobot's video decoder before LeRobot does, so that a torchcodec that cannot load costs no noise.

LeRobot 0.6.1 picks its decoder in ``lerobot.utils.import_utils.get_safe_default_video_backend``: torchcodec when
``import torchcodec`` works, else pyav, logging torchcodec's whole import error (about 110 lines of library-loading
tracebacks when no system FFmpeg is installed) on every dataset it opens. Where torchcodec cannot load, this module
marks it as absent, so LeRobot takes pyav at once and quietly; where it loads, nothing changes.

Hugging Face ``datasets`` records at its import whether torchcodec is installed (``datasets.config.
TORCHCODEC_AVAILABLE``) and then imports ``torchcodec.decoders`` whenever ``torchcodec`` is in ``sys.modules``; where
``datasets`` was imported first, the flag is set to what is true here, that torchcodec cannot be used.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import sys

TORCHCODEC = "torchcodec"
LEROBOT_DECODER_LOGGER = "lerobot.utils.import_utils"
LEROBOT_FALLBACK_NOTICE = "falling back to 'pyav'"  # LeRobot's one-line notice when torchcodec is absent

logger = logging.getLogger(__name__)


def _drop_pyav_fallback_notice(record: logging.LogRecord) -> bool:
    return LEROBOT_FALLBACK_NOTICE not in record.getMessage()


def use_pyav_when_torchcodec_cannot_load() -> bool:
    """Make LeRobot decode with pyav, silently, when torchcodec is installed but cannot be imported (a missing
    FFmpeg, a torch version it was not built for). Returns True when it did; where torchcodec imports, or is not
    installed at all, it changes nothing and returns False."""
    if sys.modules.get(TORCHCODEC) is not None or importlib.util.find_spec(TORCHCODEC) is None:
        return False
    try:
        importlib.import_module(TORCHCODEC)
    except (ImportError, OSError, RuntimeError) as err:  # the errors LeRobot's own check falls back on
        first_line = (str(err).strip().splitlines() or [""])[0]
        logger.debug(
            "torchcodec cannot be loaded (%s: %s); LeRobot decodes videos with pyav", type(err).__name__, first_line
        )
        sys.modules[TORCHCODEC] = None  # find_spec and import now report torchcodec as absent
        datasets_config = sys.modules.get("datasets.config")
        if datasets_config is not None:
            datasets_config.TORCHCODEC_AVAILABLE = False
        logging.getLogger(LEROBOT_DECODER_LOGGER).addFilter(_drop_pyav_fallback_notice)
        return True
    return False
