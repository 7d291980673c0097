"""Decoding only the frames a LeRobot 0.6.x dataset item asks for, with pyav.

Asked for the frames at several timestamps (MXT+'s observations at offsets ``[0, 5, 10]``), LeRobot 0.6.1's pyav
decoder (``video_utils.decode_video_frames_pyav``) seeks once to the keyframe before the first, decodes every frame
up to the last, and converts each decoded frame to an RGB tensor, to keep the closest frame to each timestamp: 11 to
12 decodes and conversions for three frames of a 15 fps video with a keyframe every 2 frames (LeRobot's encoding).

:func:`decode_video_frames_pyav_sparse` returns the same tensor. It decodes the sorted timestamps in runs, each
from one seek to the keyframe before its first timestamp (as LeRobot seeks for the first of all): the next timestamp
continues the current run when it is no farther ahead than the run's own seek had to decode (a new seek would cost
about as much), else it starts a new run. Every run decodes each frame from its seek on, so every timestamp's two
neighbouring frames (the last before it and the first at or after it, the only candidates for the closest frame)
are decoded however the runs fall, and LeRobot's own selection over the decoded frames (L1 distance, first of
equals, the same error type on a tolerance violation) picks the same frames. Only the picked frames are converted to
RGB, and the decoder runs on one thread (``DECODER_THREADS``; decoding is deterministic, so the pixels are the same).
A later seek that lands past its timestamp (an open-GOP keyframe, as x265 writes them, whose leading frames a decoder
drops after a seek) would miss the frame before it; the call is then decoded by LeRobot's function instead.
The process keeps the last few containers it opened (``OPEN_CONTAINERS``) and reuses one while its file is
unchanged (same inode, size and modification time; a file rewritten in place at the same size within the file
system's timestamp resolution would not be noticed). Every call seeks before it decodes, so a reused container
decodes as a fresh one does.

``install()`` (called when ``lerobot_egox`` is imported) makes LeRobot's dataset reader
(``lerobot.datasets.dataset_reader``, which ``LeRobotDataset[i]`` uses) call :func:`decode_video_frames_sparse`,
which takes this path for the ``pyav`` backend and RGB videos (keeping their frames in this process's
:mod:`~lerobot_egox.decoded_frame_cache`), on the lerobot versions it was verified on
(``lerobot_versions.VERIFIED_LEROBOT_VERSIONS``), and hands every other call (torchcodec, depth videos) to LeRobot's
``decode_video_frames`` unchanged. Set ``LEROBOT_EGOX_STOCK_VIDEO_DECODER=1`` to keep LeRobot's. A DataLoader worker
started with ``spawn`` gets it where it imports ``lerobot_egox``: with the column-view dataset reader
(``fast_delta_query``), whose class it unpickles.

The upstream fix is the same change inside ``decode_video_frames_pyav``: keep the decoded ``av.VideoFrame`` objects
and convert only the selected ones, seek again for a timestamp that lies farther ahead than a seek costs, let the
caller choose the decoder's thread count (one in DataLoader workers), and keep a few containers open (LeRobot's
torchcodec path already caches its decoders per file).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

import av
import torch
from lerobot.datasets import dataset_reader
from lerobot.datasets.video_utils import FrameTimestampError, decode_video_frames, decode_video_frames_pyav

from lerobot_egox.decoded_frame_cache import DecodedFrames, frames_through_cache, video_file_identity
from lerobot_egox.lerobot_versions import lerobot_version_is_verified

logger = logging.getLogger(__name__)

STOCK_DECODER_ENV = "LEROBOT_EGOX_STOCK_VIDEO_DECODER"
"""Environment variable; ``1`` keeps LeRobot's own video decoding."""

PYAV_BACKEND = "pyav"
# Decoder threads per video. LeRobot leaves the codec's default (for AV1's dav1d 0: one per core; FFmpeg's H.264 and
# HEVC decoders thread by slices); for dataset items, small frames decoded a few at a time in every DataLoader worker,
# the threads cost more than they give: on 2 cores three 96x96 AV1 frames
# took 0.8 to 1.3 ms per item on one thread against 1.9 to 2.7 ms by default (idle), and 1.3 to 2.1 ms against 8.4
# to 9.1 ms while training ran on the cores. Workers decode in parallel with each other instead.
DECODER_THREADS = 1
# Open containers kept per process: opening one (probing the file, setting up its decoder) took about as long as
# decoding three 96x96 frames (1.0 to 1.3 ms per item on 2 cores). A LeRobot v3 dataset keeps many episodes in one
# file per camera, so a few cover most items.
OPEN_CONTAINERS = 8
# Codecs whose keyframes start closed groups of pictures as LeRobot's encoder writes them, so that a seek to the
# keyframe before a timestamp decodes every frame from there: each timestamp then gets the same frame whatever the
# other timestamps of a call. x265 (HEVC) writes open GOPs, whose leading frames a decoder drops after a seek. A
# file of these codecs written with open GOPs elsewhere (x264 --open-gop) is excluded once a seek lands past its
# timestamp; a frame kept before that, served as the first timestamp of a later call, is not checked again.
CLOSED_GOP_CODECS = frozenset({"av1", "h264"})


class _OpenContainers:
    """The last :data:`OPEN_CONTAINERS` video containers this process opened, by path and file identity. A call
    checks a container out (no other thread can use it meanwhile; a second call on the same file opens its own) and
    back in when done. Process-wide, because LeRobot decodes several cameras in threads it starts for each item."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._containers: collections.OrderedDict[tuple, av.container.InputContainer] = collections.OrderedDict()

    def opened_keys(self) -> list[tuple]:
        with self._lock:
            return list(self._containers)

    def check_out(self, key: tuple) -> av.container.InputContainer | None:
        with self._lock:
            return self._containers.pop(key, None)

    def check_in(self, key: tuple, container: av.container.InputContainer) -> None:
        with self._lock:
            pushed_out = [self._containers.pop(key)] if key in self._containers else []
            self._containers[key] = container
            while len(self._containers) > OPEN_CONTAINERS:
                pushed_out.append(self._containers.popitem(last=False)[1])
        for old in pushed_out:
            old.close()

    def close_all(self) -> None:
        with self._lock:
            containers, self._containers = list(self._containers.values()), collections.OrderedDict()
        for container in containers:
            container.close()


_open_containers = _OpenContainers()


def close_open_containers() -> None:
    """Close the video containers this process keeps open (they are also closed as newer ones push them out)."""
    _open_containers.close_all()


def _forget_inherited_containers() -> None:
    """In a forked child, start without the parent's containers (whose file offsets a child's reads would move
    under the parent; freeing them closes only the child's copies of their files) and with a fresh lock."""
    global _open_containers
    _open_containers = _OpenContainers()


os.register_at_fork(after_in_child=_forget_inherited_containers)


@contextlib.contextmanager
def _video_container(video_path: str) -> Iterator[av.container.InputContainer]:
    """An open container of ``video_path``, reused while the file is unchanged (same inode, size and modification
    time); one that raised is closed."""
    key = video_file_identity(video_path)
    container = _open_containers.check_out(key)
    try:
        if container is None:
            container = av.open(video_path)
            container.streams.video[0].codec_context.thread_count = DECODER_THREADS
        yield container
    except BaseException:
        if container is not None:
            container.close()
        raise
    _open_containers.check_in(key, container)


def decode_video_frames_pyav_sparse(
    video_path: Path | str, timestamps: Sequence[float], tolerance_s: float, return_uint8: bool = False
) -> torch.Tensor:
    """The frames of an RGB video closest to ``timestamps``, as ``decode_video_frames_pyav`` returns them
    ((len(timestamps), C, H, W); uint8, or float32 in [0, 1]), decoding only what they need."""
    return _as_returned(decode_frames_uint8(str(video_path), timestamps, tolerance_s).frames, return_uint8)


def decode_frames_uint8(video_path: str, timestamps: Sequence[float], tolerance_s: float) -> DecodedFrames:
    """:func:`decode_video_frames_pyav_sparse`'s uint8 frames, and whether each is the frame of its own timestamp
    whatever the other timestamps of the call (see :class:`DecodedFrames`)."""
    loaded_ts: list[float] = []
    loaded_frames: list[av.VideoFrame] = []
    with _video_container(video_path) as container:
        stream = container.streams.video[0]
        per_query = stream.codec_context.codec.canonical_name in CLOSED_GOP_CODECS
        first_frame_ts = float((stream.start_time or 0) * stream.time_base)
        decoded = None  # the frames of the current run, from its seek on
        landed_ts = run_end_ts = 0.0  # where the current run's seek landed, and its last decoded frame
        for query in sorted(set(timestamps)):
            if decoded is not None and run_end_ts >= query:
                continue  # the run has decoded past it, and everything before since its seek
            first_run = decoded is None
            if first_run or query - run_end_ts > run_end_ts - landed_ts:
                container.seek(round(query / stream.time_base) - 1, backward=True, any_frame=False, stream=stream)
                decoded, landed_ts = container.decode(stream), None
            for frame in decoded:
                if frame.pts is None:
                    continue
                current_ts = float(frame.pts * stream.time_base)
                if landed_ts is None:
                    if current_ts >= query and not first_run:
                        # A seek landed past its target (an open-GOP keyframe, whose leading frames the decoder
                        # drops after a seek), so the frame before ``query`` is missing: decode as LeRobot does.
                        frames = decode_video_frames_pyav(video_path, list(timestamps), tolerance_s, return_uint8=True)
                        return DecodedFrames(frames, per_query=False)
                    if current_ts > max(query, first_frame_ts):
                        # The first seek landed past its target, as LeRobot's own seek does: the frames then
                        # depend on the call's first timestamp.
                        per_query = False
                    landed_ts = current_ts
                run_end_ts = current_ts
                if not loaded_ts or current_ts > loaded_ts[-1]:
                    loaded_ts.append(current_ts)
                    loaded_frames.append(frame)
                if current_ts >= query:
                    break
            landed_ts = run_end_ts if landed_ts is None else landed_ts
    if not loaded_frames:
        raise FrameTimestampError(
            f"No frames could be decoded from {video_path} in the timestamp range [{min(timestamps)}, "
            f"{max(timestamps)}]."
        )
    query_ts = torch.tensor(list(timestamps))
    loaded_ts_t = torch.tensor(loaded_ts)
    distance, closest = torch.cdist(query_ts[:, None], loaded_ts_t[:, None], p=1).min(1)
    within_tolerance = distance < tolerance_s
    if not within_tolerance.all():
        raise FrameTimestampError(
            f"One or several query timestamps violate the tolerance ({distance[~within_tolerance]} > "
            f"{tolerance_s=}): the closest frame in the video is too far away in time."
            f"\nqueried timestamps: {query_ts}\nloaded timestamps: {loaded_ts_t}\nvideo: {video_path}\nbackend: pyav"
        )
    converted: dict[int, torch.Tensor] = {}
    for index in closest.tolist():
        if index not in converted:
            rgb = loaded_frames[index].to_ndarray(format="rgb24")
            converted[index] = torch.from_numpy(rgb).permute(2, 0, 1).contiguous()
    return DecodedFrames(torch.stack([converted[index] for index in closest.tolist()]), per_query)


def _as_returned(frames: torch.Tensor, return_uint8: bool) -> torch.Tensor:
    """uint8 frames as LeRobot's decoders return them: uint8, or float32 in [0, 1]."""
    return frames if return_uint8 else frames.type(torch.float32) / 255


def decode_video_frames_sparse(
    video_path: Path | str,
    timestamps: list[float],
    tolerance_s: float,
    backend: str | None = None,
    return_uint8: bool = False,
    is_depth: bool = False,
) -> torch.Tensor:
    """LeRobot's ``decode_video_frames``, with :func:`decode_video_frames_pyav_sparse` for pyav and RGB videos, whose
    frames this process's :mod:`~lerobot_egox.decoded_frame_cache` keeps."""
    if backend == PYAV_BACKEND and not is_depth:
        frames = frames_through_cache(str(video_path), timestamps, tolerance_s, decode_frames_uint8)
        return _as_returned(frames, return_uint8)
    return decode_video_frames(video_path, timestamps, tolerance_s, backend, return_uint8, is_depth)


def is_installed() -> bool:
    """Whether LeRobot's dataset reader decodes with :func:`decode_video_frames_sparse`."""
    return dataset_reader.decode_video_frames is decode_video_frames_sparse


def install() -> bool:
    """Make LeRobot's dataset reader decode with :func:`decode_video_frames_sparse` on verified lerobot versions;
    return whether it does."""
    if os.environ.get(STOCK_DECODER_ENV) == "1":
        logger.info("%s=1: LeRobot's own video decoding is kept", STOCK_DECODER_ENV)
        return False
    if not lerobot_version_is_verified("video decoding"):
        return False
    if dataset_reader.decode_video_frames not in (decode_video_frames, decode_video_frames_sparse):
        logger.info("LeRobot's dataset reader already decodes with another function: it is kept")
        return False
    dataset_reader.decode_video_frames = decode_video_frames_sparse
    return True


def uninstall() -> None:
    """Make LeRobot's dataset reader decode with LeRobot's own ``decode_video_frames`` again."""
    dataset_reader.decode_video_frames = decode_video_frames
