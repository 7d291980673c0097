"""Decoded video frames kept in memory, so that a DataLoader worker decodes each frame of a dataset once.

Training reads each video frame many times: 3,000 steps at batch 32 over a 16,000-frame dataset ask for every frame
about six times, and MXT+'s dreaming asks again at each of its offsets. LeRobot 0.6.1's ``lerobot-train`` keeps its
DataLoader workers for the whole run (``--persistent_workers`` is true by default), so a worker that keeps the
frames it decoded serves the later reads without decoding them again.

:class:`DecodedFrameCache` holds uint8 frames (C, H, W; 27 KiB for a 96x96 RGB frame) under a byte budget per
process, the least recently used pushed out first. A frame is found by its video file (path, inode, size and
modification time: a rewritten file is a new one), its query timestamp and the tolerance: the frame that a query
gets is the closest to its timestamp, which the sparse decoder finds however the other queries of the call fall, so
a cached frame is the one a fresh decode would return. :func:`frames_through_cache` decodes only the queries it does
not hold and returns exactly what the decoder returns for the whole call (the same error, naming every queried
timestamp, where a query is beyond the tolerance).

The budget is ``LEROBOT_EGOX_FRAME_CACHE_MB`` MiB per process (:data:`DEFAULT_BUDGET_MB` by default; ``0`` turns the
cache off). Every DataLoader worker holds its own cache, so training with ``--num_workers=N`` holds up to N budgets.
"""

from __future__ import annotations

import collections
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from lerobot.datasets.video_utils import FrameTimestampError

BUDGET_ENV = "LEROBOT_EGOX_FRAME_CACHE_MB"
"""Environment variable: the cache's budget in MiB per process; ``0`` turns it off."""

# 1 GiB holds 38,000 frames of 96x96 RGB: every frame of the cpu plan's pretraining mixture (32,516 frames), and
# 7,000 of 224x224.
DEFAULT_BUDGET_MB = 1024
BYTES_PER_MB = 1024 * 1024

FrameKey = tuple[tuple, float, float]
"""(video file identity, query timestamp in s, tolerance in s)."""

Decoder = Callable[[str, Sequence[float], float], torch.Tensor]
"""(video path, timestamps, tolerance_s) -> uint8 frames (len(timestamps), C, H, W)."""


def budget_bytes_from_env() -> int:
    """The budget that ``LEROBOT_EGOX_FRAME_CACHE_MB`` asks for, in bytes."""
    text = os.environ.get(BUDGET_ENV, "").strip()
    if not text:
        return DEFAULT_BUDGET_MB * BYTES_PER_MB
    try:
        megabytes = float(text)
    except ValueError:
        raise ValueError(f"{BUDGET_ENV}={text!r} is not a number of MiB (0 turns the frame cache off)") from None
    if not megabytes >= 0:
        raise ValueError(f"{BUDGET_ENV}={text!r} must be a number of MiB >= 0 (0 turns the frame cache off)")
    return int(megabytes * BYTES_PER_MB)


@dataclass
class CacheCounts:
    """What a cache has served: frames found, frames decoded, and what it holds now."""

    hits: int
    misses: int
    frames: int
    bytes: int


class DecodedFrameCache:
    """uint8 frames by :data:`FrameKey`, within ``budget_bytes``, the least recently used pushed out first; safe to
    use from several threads (LeRobot decodes an item's cameras in threads of their own)."""

    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = budget_bytes
        self._lock = threading.Lock()
        self._frames: collections.OrderedDict[FrameKey, torch.Tensor] = collections.OrderedDict()
        self._bytes = 0
        self._hits = 0
        self._misses = 0

    def get(self, key: FrameKey) -> torch.Tensor | None:
        """The frame kept for ``key``, or None (counted as a miss)."""
        with self._lock:
            frame = self._frames.get(key)
            if frame is None:
                self._misses += 1
                return None
            self._frames.move_to_end(key)
            self._hits += 1
            return frame

    def put(self, key: FrameKey, frame: torch.Tensor) -> None:
        """Keep ``frame`` (uint8) for ``key``, pushing out the least recently used frames beyond the budget; a frame
        larger than the whole budget is not kept."""
        if frame.dtype != torch.uint8:
            raise TypeError(f"the frame cache keeps uint8 frames, got {frame.dtype}")
        size = frame.numel()
        if size > self.budget_bytes:
            return
        frame = frame.clone()  # not a view into the caller's batch, which would keep all of it alive
        with self._lock:
            old = self._frames.pop(key, None)
            if old is not None:
                self._bytes -= old.numel()
            self._frames[key] = frame
            self._bytes += size
            while self._bytes > self.budget_bytes:
                self._bytes -= self._frames.popitem(last=False)[1].numel()

    def counts(self) -> CacheCounts:
        with self._lock:
            return CacheCounts(self._hits, self._misses, len(self._frames), self._bytes)

    def clear(self) -> None:
        """Forget every frame and the counts."""
        with self._lock:
            self._frames.clear()
            self._bytes = self._hits = self._misses = 0

    def reset_lock(self) -> None:
        """A fresh lock, for a forked child (the parent's may have been held by a thread the child does not have)."""
        self._lock = threading.Lock()


_cache = DecodedFrameCache(budget_bytes_from_env())
os.register_at_fork(after_in_child=lambda: _cache.reset_lock())


def process_cache() -> DecodedFrameCache:
    """This process's cache (a forked child starts with a copy of its parent's frames)."""
    return _cache


def video_file_identity(video_path: str) -> tuple:
    """(path, inode, size, modification time in ns): a file rewritten in place is a new identity (unless rewritten
    at the same size within the file system's timestamp resolution)."""
    stat = os.stat(video_path)
    return (video_path, stat.st_ino, stat.st_size, stat.st_mtime_ns)


def frames_through_cache(
    video_path: str, timestamps: Sequence[float], tolerance_s: float, decode: Decoder
) -> torch.Tensor:
    """``decode(video_path, timestamps, tolerance_s)``, decoding only the timestamps this process's cache does not
    hold (which it then keeps); uint8 (len(timestamps), C, H, W). ``decode`` must return, for each timestamp, the
    same frame whatever other timestamps it is called with."""
    cache = _cache
    if cache.budget_bytes == 0:
        return decode(video_path, timestamps, tolerance_s)
    identity = video_file_identity(video_path)
    found = {ts: cache.get((identity, ts, tolerance_s)) for ts in dict.fromkeys(timestamps)}
    missing = [ts for ts, frame in found.items() if frame is None]
    if missing:
        try:
            decoded = decode(video_path, missing, tolerance_s)
        except FrameTimestampError:
            # Raise the decoder's own error for the whole call, which names every queried timestamp.
            return decode(video_path, timestamps, tolerance_s)
        for ts, frame in zip(missing, decoded, strict=True):
            cache.put((identity, ts, tolerance_s), frame)
            found[ts] = frame
    return torch.stack([found[ts] for ts in timestamps])
