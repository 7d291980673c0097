"""Streaming video reading: frame selection, resizing, segments of concatenated files and clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from human_recordings import write_mp4

from lerobot_egox.dataset_converters.video import iter_frames, video_info
from lerobot_egox.errors import EgoXDataError


def test_selected_frames_are_the_requested_ones_resized(tmp_path: Path):
    path = tmp_path / "v.mp4"
    write_mp4(path, 30, hw=(48, 64))
    assert video_info(path) == (30, 48, 64)
    frames = list(iter_frames(path, [0, 3, 3, 29], (16, 20)))
    assert [f.shape for f in frames] == [(16, 20, 3)] * 4
    assert [round(float(f.mean()) / 5) for f in frames] == [0, 3, 3, 29]


def test_start_time_addresses_a_segment(tmp_path: Path):
    path = tmp_path / "v.mp4"
    write_mp4(path, 40, fps=20)
    frames = list(iter_frames(path, [0, 1, 10], (8, 8), start_time=1.0))  # frame 20 is at 1.0 s
    assert [round(float(f.mean()) / 5) for f in frames] == [20, 21, 30]


def test_too_short_and_unreadable_videos_raise(tmp_path: Path):
    path = tmp_path / "v.mp4"
    write_mp4(path, 5)
    with pytest.raises(EgoXDataError, match="ends after 5 frames") as err:
        list(iter_frames(path, [2, 7], (8, 8)))
    assert (err.value.file, err.value.frame, err.value.field) == (str(path), 7, "video")
    path.write_bytes(b"\x00" * 100)
    with pytest.raises(EgoXDataError, match="cannot open video"):
        video_info(path)
    with pytest.raises(EgoXDataError, match="cannot open video"):
        list(iter_frames(tmp_path / "missing.mp4", [0], (8, 8)))
