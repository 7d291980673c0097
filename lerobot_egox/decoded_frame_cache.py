"""Decoded video frames kept in memory, so that a DataLoader worker decodes each frame of a dataset once.

Training reads each video frame many times: 3,000 steps at batch 32 over a 16,000-frame dataset ask for every frame
about six times, and MXT+'s dreaming asks again at each of its offsets. LeRobot 0.6.1's ``lerobot-train`` keeps its
DataLoader workers for the whole run (``--persistent_workers`` is true by default), so a worker that keeps the
frames it decoded serves the later reads without decoding them again.

:class:`DecodedFrameCache` holds uint8 frames (C, H, W; 27 KiB for a 96x96 RGB frame) under a byte budget per
process, the least recently used pushed out first, in slabs of :data:`SLAB_BYTES` (large blocks, so that many small
frames do not fragment the heap). A frame is found by its video file (path, inode, size and modification time: a
rewritten file is a new one), its query timestamp and the tolerance. :func:`frames_through_cache` decodes only the
queries it does not hold and returns what the decoder returns for the whole call (the same error, naming every
queried timestamp, where a query is beyond the tolerance). That holds where each timestamp gets its frame whatever
the other timestamps of a call, which the decoder reports (:class:`DecodedFrames`); a video where it does not (an
open-GOP keyframe that a seek lands past) is decoded call by call and never cached.

The budget is ``LEROBOT_EGOX_FRAME_CACHE_MB`` MiB per process, read when ``lerobot_egox`` is imported
(:data:`DEFAULT_BUDGET_MB` by default; ``0`` turns the cache off). Every DataLoader worker holds its own cache, so
training with ``--num_workers=N`` holds up to N budgets, each plus a partly filled slab per frame shape kept; where
frames of several shapes push each other out, a shape's slabs stay until its last frame goes.
"""

from __future__ import annotations

import collections
import math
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
# Frames are kept in slabs of this size (or one frame, if larger): a large block is mapped on its own instead of
# being cut from the heap, where 27 KiB frames kept between short-lived decoding buffers grew the resident memory of a
# process to several times the frames' bytes.
SLAB_BYTES = 8 * BYTES_PER_MB

FrameKey = tuple[tuple, float, float]
"""(video file identity, query timestamp in s, tolerance in s)."""


@dataclass(frozen=True)
class DecodedFrames:
    """A decoder's uint8 frames (N, C, H, W) and whether each is the frame of its own timestamp whatever the other
    timestamps of the call (``per_query``); only such frames may be kept."""

    frames: torch.Tensor
    per_query: bool


Decoder = Callable[[str, Sequence[float], float], DecodedFrames]
"""(video path, timestamps, tolerance_s) -> the frames of those timestamps."""


def budget_bytes_from_env() -> int:
    """The budget that ``LEROBOT_EGOX_FRAME_CACHE_MB`` asks for, in bytes."""
    text = os.environ.get(BUDGET_ENV, "").strip()
    if not text:
        return DEFAULT_BUDGET_MB * BYTES_PER_MB
    try:
        megabytes = float(text)
    except ValueError:
        megabytes = math.nan
    if not (math.isfinite(megabytes) and megabytes >= 0):
        raise ValueError(f"{BUDGET_ENV}={text!r} must be a number of MiB >= 0 (0 turns the frame cache off)")
    return int(megabytes * BYTES_PER_MB)


@dataclass
class CacheCounts:
    """What a cache has served and holds: frames found, frames looked up and not found, the frames kept, their bytes,
    and the bytes of the slabs allocated for them."""

    hits: int
    misses: int
    frames: int
    frame_bytes: int
    slab_bytes: int


class _Slabs:
    """Slots for frames of one shape, in slabs allocated as needed; a freed slot is reused."""

    def __init__(self, shape: torch.Size) -> None:
        self.shape = shape
        self.slots_per_slab = max(1, SLAB_BYTES // math.prod(shape))
        self.slabs: list[torch.Tensor] = []
        self.free: list[tuple[int, int]] = []

    def take(self) -> tuple[int, int]:
        if not self.free:
            self.slabs.append(torch.empty((self.slots_per_slab, *self.shape), dtype=torch.uint8))
            index = len(self.slabs) - 1
            self.free = [(index, slot) for slot in reversed(range(self.slots_per_slab))]
        return self.free.pop()

    def nbytes(self) -> int:
        return sum(slab.numel() for slab in self.slabs)


class DecodedFrameCache:
    """uint8 frames by :data:`FrameKey`, within ``budget_bytes``, the least recently used pushed out first; safe to
    use from several threads (LeRobot decodes an item's cameras in threads of their own)."""

    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = budget_bytes
        self._lock = threading.Lock()
        self.clear()

    def get(self, key: FrameKey) -> torch.Tensor | None:
        """A copy of the frame kept for ``key``, or None (counted as a miss)."""
        with self._lock:
            place = self._places.get(key)
            if place is None:
                self._misses += 1
                return None
            self._places.move_to_end(key)
            self._hits += 1
            shape, slab, slot = place
            return self._slabs[shape].slabs[slab][slot].clone()

    def put(self, key: FrameKey, frame: torch.Tensor) -> None:
        """Keep a copy of ``frame`` (uint8) for ``key``, pushing out the least recently used frames beyond the
        budget; a frame larger than the whole budget is not kept."""
        if frame.dtype != torch.uint8:
            raise TypeError(f"the frame cache keeps uint8 frames, got {frame.dtype}")
        size = frame.numel()
        if size == 0 or size > self.budget_bytes:
            return
        with self._lock:
            if key[0] in self._excluded:
                return
            self._release(key)
            while self._frame_bytes + size > self.budget_bytes:
                self._release(next(iter(self._places)))
            slabs = self._slabs.setdefault(frame.shape, _Slabs(frame.shape))
            slab, slot = slabs.take()
            slabs.slabs[slab][slot].copy_(frame)
            self._places[key] = (frame.shape, slab, slot)
            self._frame_bytes += size

    def _release(self, key: FrameKey) -> None:
        place = self._places.pop(key, None)
        if place is not None:
            shape, slab, slot = place
            slabs = self._slabs[shape]
            slabs.free.append((slab, slot))
            self._frame_bytes -= math.prod(shape)
            if len(slabs.free) == len(slabs.slabs) * slabs.slots_per_slab:
                del self._slabs[shape]  # no frame of this shape left: its slabs go

    def exclude(self, video: tuple) -> None:
        """Forget the frames of ``video`` (a file identity) and keep none of it from now on."""
        with self._lock:
            self._excluded.add(video)
            for key in [key for key in self._places if key[0] == video]:
                self._release(key)

    def is_excluded(self, video: tuple) -> bool:
        with self._lock:
            return video in self._excluded

    def counts(self) -> CacheCounts:
        with self._lock:
            slab_bytes = sum(slabs.nbytes() for slabs in self._slabs.values())
            return CacheCounts(self._hits, self._misses, len(self._places), self._frame_bytes, slab_bytes)

    def clear(self) -> None:
        """Forget every frame, excluded video and count, and free the slabs."""
        with self._lock:
            self._places: collections.OrderedDict[FrameKey, tuple[torch.Size, int, int]] = collections.OrderedDict()
            self._slabs: dict[torch.Size, _Slabs] = {}
            self._excluded: set[tuple] = set()
            self._frame_bytes = self._hits = self._misses = 0

    def lock_for_fork(self) -> None:
        self._lock.acquire()

    def unlock_after_fork(self) -> None:
        self._lock.release()

    def reset_lock(self) -> None:
        """A fresh lock, for a forked child (whose copy of the lock was held by the forking thread)."""
        self._lock = threading.Lock()


_cache = DecodedFrameCache(budget_bytes_from_env())
# A fork waits for the lock, so that no other thread is half way through changing the cache in the child's copy.
os.register_at_fork(
    before=lambda: _cache.lock_for_fork(),
    after_in_parent=lambda: _cache.unlock_after_fork(),
    after_in_child=lambda: _cache.reset_lock(),
)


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
    """``decode(video_path, timestamps, tolerance_s).frames``, decoding only the timestamps this process's cache
    does not hold (which it then keeps); uint8 (len(timestamps), C, H, W)."""
    cache = _cache
    timestamps = [float(ts) for ts in timestamps]
    identity = video_file_identity(video_path) if cache.budget_bytes > 0 else None
    if identity is None or cache.is_excluded(identity):
        return decode(video_path, timestamps, tolerance_s).frames
    found = {ts: cache.get((identity, ts, tolerance_s)) for ts in dict.fromkeys(timestamps)}
    missing = [ts for ts, frame in found.items() if frame is None]
    if missing:
        try:
            decoded = decode(video_path, missing, tolerance_s)
        except FrameTimestampError:
            # Raise the decoder's own error for the whole call, which names every queried timestamp.
            return decode(video_path, timestamps, tolerance_s).frames
        if not decoded.per_query:
            cache.exclude(identity)
            return decode(video_path, timestamps, tolerance_s).frames
        for ts, frame in zip(missing, decoded.frames, strict=True):
            cache.put((identity, ts, tolerance_s), frame)
            found[ts] = frame
    return torch.stack([found[ts] for ts in timestamps])
