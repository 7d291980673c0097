"""Nearest-frame resampling to the EgoX frame rate."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_egox.dataset_converters.resampling import resample_indices


def test_integer_downsampling_takes_every_nth_frame():
    np.testing.assert_array_equal(resample_indices(40, 30), np.arange(0, 40, 2))
    np.testing.assert_array_equal(resample_indices(41, 30), np.arange(0, 41, 2))
    np.testing.assert_array_equal(resample_indices(10, 15), np.arange(10))


def test_other_rates_pick_the_nearest_frame_in_time():
    idx = resample_indices(50, 50)  # 0.98 s -> EgoX frames at 0, 1/15, ..., 14/15 s
    assert len(idx) == 15
    np.testing.assert_array_equal(idx, np.rint(np.arange(15) / 15 * 50).astype(int))
    slow = resample_indices(6, 10)  # upsampling repeats frames
    assert len(slow) == 8 and list(slow) == [0, 1, 1, 2, 3, 3, 4, 5]


def test_invalid_arguments_raise():
    with pytest.raises(ValueError):
        resample_indices(0, 30)
    with pytest.raises(ValueError):
        resample_indices(10, 0)


@pytest.mark.parametrize("fps", [float("nan"), float("inf")])
def test_non_finite_frame_rates_raise(fps: float):
    with pytest.raises(ValueError, match="frame rates must be positive"):
        resample_indices(10, fps)
