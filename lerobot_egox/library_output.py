"""Keeping the libraries under the EgoX command lines quiet, so that each long job shows one progress bar.

LeRobot 0.6.1's dataset writer runs ``datasets.Dataset.map`` on every saved episode (a ``Map:`` progress bar per
episode), and its video code hands FFmpeg's logging back to FFmpeg's default after each encode, so the MP4 muxer's
notice ("[mp4 @ 0x...] Starting second pass: moving the moov atom ...") reaches the terminal once per video.
The AV1 encoder's configuration page is kept off by :mod:`lerobot_egox.dataset_writer` (``SVT_LOG``), and
torchcodec's fallback traceback by :mod:`lerobot_egox.video_backend`.
"""

from __future__ import annotations

FFMPEG_LEVEL = "WARNING"  # FFmpeg messages below this level (its INFO notices) are dropped


def quiet_library_output() -> None:
    """Hide ``datasets``' progress bars and FFmpeg's notices for the rest of the process; FFmpeg's warnings and
    errors, and every Python warning and log message, still print."""
    import av
    import datasets

    datasets.disable_progress_bars()
    av.logging.set_libav_level(getattr(av.logging, FFMPEG_LEVEL))
