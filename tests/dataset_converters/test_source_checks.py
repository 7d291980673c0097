"""The shared source checks refuse exactly what cannot become correct EgoX data (generated inputs)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from human_recordings import write_npz
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lerobot_egox.dataset_converters.hand_tracking import load_hand_tracking
from lerobot_egox.dataset_converters.source_checks import (
    FLOAT32_MAX,
    MAX_SOURCE_FPS,
    MIN_SOURCE_FPS,
    check_confidence_threshold,
    check_fps,
    check_number,
)
from lerobot_egox.errors import EgoXDataError

EXAMPLES = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@EXAMPLES
@given(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**12), 10**12))
def test_fps_is_accepted_exactly_in_range(fps: float):
    if MIN_SOURCE_FPS <= fps <= MAX_SOURCE_FPS:
        assert check_fps(np.array(fps), "f") == float(fps)
    else:
        with pytest.raises(EgoXDataError) as err:
            check_fps(np.array(fps), "f")
        assert (err.value.file, err.value.field) == ("f", "fps")


@EXAMPLES
@given(st.text() | st.booleans() | st.none() | st.lists(st.floats(), min_size=2))
def test_fps_that_is_no_number_is_refused(fps: object):
    with pytest.raises(EgoXDataError, match="must be a number"):
        check_fps(fps, "f")


@EXAMPLES
@given(st.floats(allow_nan=True, allow_infinity=True))
def test_confidence_threshold_is_accepted_exactly_in_the_unit_interval(value: float):
    if 0.0 <= value <= 1.0:
        assert check_confidence_threshold(value) == value
    else:
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            check_confidence_threshold(value)


@EXAMPLES
@given(st.floats(allow_nan=True, allow_infinity=True) | st.booleans() | st.text() | st.none())
def test_mapping_numbers_must_be_finite_float32(value: object):
    ok = isinstance(value, float) and math.isfinite(value) and abs(value) <= FLOAT32_MAX
    if ok:
        assert check_number(value, "m.json", "offset") == value
    else:
        with pytest.raises(EgoXDataError) as err:
            check_number(value, "m.json", "offset")
        assert (err.value.file, err.value.field) == ("m.json", "offset")


@pytest.fixture(scope="module")
def npz_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_npz(tmp_path_factory.mktemp("npz") / "ep.npz")


@EXAMPLES
@given(st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=8))
def test_corrupted_npz_loads_or_is_refused_naming_the_file(tmp_path: Path, npz_file: Path, flips: list):
    """Bytes overwritten anywhere in a valid archive: the file loads, or an EgoXDataError names it (no raw error)."""
    data = bytearray(npz_file.read_bytes())
    for where, value in flips:
        data[int(where * len(data))] = value
    path = tmp_path / "corrupt.npz"
    path.write_bytes(bytes(data))
    try:
        load_hand_tracking(path)
    except EgoXDataError as err:
        assert err.file == str(path)
