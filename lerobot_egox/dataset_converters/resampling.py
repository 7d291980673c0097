"""Resampling source frames to the EgoX frame rate by nearest-frame selection.

EgoX frame ``k`` is at time ``k / layout.FPS``; it takes the source frame nearest to that time. Downsampling by an
integer factor (EgoDex 30 Hz -> 15 Hz) picks every n-th frame exactly; a slower source repeats frames.
"""

from __future__ import annotations

import numpy as np

from lerobot_egox import layout


def resample_indices(num_frames: int, source_fps: float, target_fps: float = layout.FPS) -> np.ndarray:
    """Source frame indices of the EgoX frames covering ``num_frames`` source frames recorded at ``source_fps``."""
    if num_frames <= 0:
        raise ValueError(f"num_frames must be positive, got {num_frames}")
    if not (np.isfinite(source_fps) and np.isfinite(target_fps) and source_fps > 0 and target_fps > 0):
        raise ValueError(f"frame rates must be positive and finite, got source {source_fps} and target {target_fps}")
    duration = (num_frames - 1) / source_fps
    count = int(np.floor(duration * target_fps + 1e-9)) + 1
    times = np.arange(count) / target_fps
    return np.minimum(np.rint(times * source_fps + 1e-9).astype(np.int64), num_frames - 1)
