"""Checks on source inputs that every converter shares: files, frame rates, numeric arrays, poses, output values.

Each check raises :class:`~lerobot_egox.errors.EgoXDataError` naming the source file, the frame and the field,
and saying what to do, so that bad input is refused before it can turn into wrong output, a hang or a blow-up.
"""

from __future__ import annotations

import math
import stat
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_egox import geometry
from lerobot_egox.dataset_writer import ROTATION_TOLERANCE
from lerobot_egox.errors import EgoXDataError

MIN_SOURCE_FPS = 1.0  # Hz; slower sources would repeat every frame more than 15 times at the EgoX rate
MAX_SOURCE_FPS = 1000.0  # Hz; no camera-based recording is faster, larger values are a unit mistake
FLOAT32_MAX = float(np.finfo(np.float32).max)  # EgoX values are stored as float32


def check_regular_file(path: str | Path, field: str | None = None) -> Path:
    """``path`` if it is an existing regular file; a FIFO, device or directory would block or fail on opening."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except OSError as err:
        raise EgoXDataError(f"cannot read: {err.strerror}", file=str(path), field=field) from None
    if not stat.S_ISREG(mode):
        kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO, socket or device"
        raise EgoXDataError(
            f"is {kind}, not a regular file; replace it with the file itself", file=str(path), field=field
        )
    return path


def check_fps(value: Any, file: str, field: str = "fps") -> float:
    """A source frame rate as a float in [MIN_SOURCE_FPS, MAX_SOURCE_FPS] Hz."""
    array = np.asarray(value)
    if array.size != 1 or array.dtype.kind not in "iuf":
        raise EgoXDataError(f"must be a number in Hz, got {value!r}", file=file, field=field)
    fps = float(array.item())
    if not MIN_SOURCE_FPS <= fps <= MAX_SOURCE_FPS:
        raise EgoXDataError(
            f"{fps:g} Hz is outside [{MIN_SOURCE_FPS:g}, {MAX_SOURCE_FPS:g}] Hz; give the recording's frame rate in Hz",
            file=file,
            field=field,
        )
    return fps


def check_confidence_threshold(value: float) -> float:
    """A tracking-confidence threshold in [0, 1] (NaN, inf and values outside would mask everything or nothing)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
        raise ValueError(f"confidence threshold must be a number in [0, 1], got {value!r}")
    return float(value)


def check_array(value: Any, name: str, shape: tuple[int | None, ...], file: str) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (``None`` = any size) whose entries are finite and fit float32, or
    an EgoXDataError naming the file, the field and the first bad frame."""
    if value is None:
        raise EgoXDataError("missing", file=file, field=name)
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise EgoXDataError(
            f"not numeric (dtype {np.asarray(value).dtype}); store numbers", file=file, field=name
        ) from None
    if array.ndim != len(shape) or any(e is not None and e != s for e, s in zip(shape, array.shape, strict=True)):
        expected = "(" + ", ".join("N" if e is None else str(e) for e in shape) + ")"
        raise EgoXDataError(f"shape {array.shape}, expected {expected}", file=file, field=name)
    ok = np.isfinite(array) & (np.abs(array) <= FLOAT32_MAX)
    ok = ok.reshape(len(array), -1).all(axis=1) if array.ndim else ok
    if not np.all(ok):
        frame = int(np.flatnonzero(~ok)[0]) if array.ndim else None
        raise EgoXDataError("non-finite value (NaN, inf or beyond float32)", file=file, frame=frame, field=name)
    return array


def check_unit_interval(array: np.ndarray, name: str, file: str) -> np.ndarray:
    """``array`` (confidences, frame first) with every entry in [0, 1]; names the first bad frame."""
    outside = ((array < 0) | (array > 1)).reshape(len(array), -1).any(axis=1)
    if outside.any():
        frame = int(np.flatnonzero(outside)[0])
        values = np.ravel(array[frame])
        value = values[(values < 0) | (values > 1)][0]
        raise EgoXDataError(
            f"confidence {value:g} is outside [0, 1]; rescale the tracker's confidences to [0, 1]",
            file=file,
            frame=frame,
            field=name,
        )
    return array


def check_rigid(transforms: np.ndarray, name: str, file: str) -> None:
    """``(N, 4, 4)`` transforms must be rigid (orthonormal rotation, last row 0 0 0 1); names the first bad frame."""
    rotation_error = np.asarray(geometry.rotation_error(transforms[:, :3, :3])).reshape(len(transforms))
    row_error = np.abs(transforms[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = (rotation_error > ROTATION_TOLERANCE) | (row_error > ROTATION_TOLERANCE)
    if bad.any():
        frame = int(np.flatnonzero(bad)[0])
        raise EgoXDataError(
            f"not a rigid transform (rotation error {rotation_error[frame]:.3g}); poses must be unscaled 4x4 "
            "world-from-frame transforms",
            file=file,
            frame=frame,
            field=name,
        )


def check_output_values(slots: dict[str, Any], file: str, frame: int, episode: int | None = None) -> None:
    """Every computed slot value (state or action) must be finite as the float32 it is stored as; names the source
    frame and the slot."""
    for name, value in slots.items():
        if value is None:
            continue
        array = np.asarray(value, dtype=np.float64)
        if not (np.isfinite(array) & (np.abs(array) <= FLOAT32_MAX)).all():
            raise EgoXDataError(
                "computed value is not finite as float32 (NaN, inf or beyond 3.4e38); check the source values "
                "and the mapping's scale and offset",
                file=file,
                episode=episode,
                frame=frame,
                field=name,
            )


def check_number(value: Any, file: str, field: str) -> float:
    """A JSON number (not a bool, not a string) that is finite and fits float32."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise EgoXDataError(f"must be a finite number, got {value!r}", file=file, field=field)
    if abs(value) > FLOAT32_MAX:
        raise EgoXDataError(f"{value:g} does not fit float32 (|x| <= 3.4e38)", file=file, field=field)
    return float(value)
