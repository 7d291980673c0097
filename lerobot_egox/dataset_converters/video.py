"""Streaming video input for converters: decode frames one at a time with PyAV, keep the requested ones, resize.

Memory does not depend on the video's length: frames are decoded sequentially and dropped unless selected.
Every failure (unreadable file, decoding error, a video shorter than the poses) raises
:class:`~lerobot_egox.errors.EgoXDataError` naming the file, the frame and the field ``video``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import av
import numpy as np

from lerobot_egox.dataset_converters.source_checks import check_regular_file
from lerobot_egox.errors import EgoXDataError

VIDEO_FIELD = "video"
DECODER_THREADS = 2


def _open(path: Path) -> av.container.InputContainer:
    if path.exists():  # a FIFO would block the demuxer forever
        check_regular_file(path, VIDEO_FIELD)
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError) as err:
        raise EgoXDataError(f"cannot open video: {err}", file=str(path), field=VIDEO_FIELD) from None
    if not container.streams.video:
        container.close()
        raise EgoXDataError("no video stream", file=str(path), field=VIDEO_FIELD)
    return container


def video_info(path: str | Path) -> tuple[int, int, int]:
    """``(num_frames, height, width)`` of the first video stream, counting packets when the header has no count."""
    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        height, width = stream.codec_context.height, stream.codec_context.width
        frames = stream.frames
        if not frames:
            try:
                frames = sum(1 for packet in container.demux(stream) if packet.size)
            except av.FFmpegError as err:
                raise EgoXDataError(f"cannot read video packets: {err}", file=str(path), field=VIDEO_FIELD) from None
        return int(frames), int(height), int(width)
    finally:
        container.close()


def iter_frames(
    path: str | Path,
    indices: Sequence[int],
    size: tuple[int, int],
    start_time: float = 0.0,
) -> Iterator[np.ndarray]:
    """Yield uint8 ``(height, width, 3)`` RGB frames at the non-decreasing frame ``indices`` (a repeated index is
    yielded again), resized to ``size = (height, width)``.

    Frames are counted from the first one whose timestamp is at or after ``start_time`` (seconds), so a segment of a
    concatenated video (LeRobot v3.0 stores many episodes per file) is addressed by episode-local indices.
    """
    path = Path(path)
    wanted = np.asarray(indices, dtype=np.int64)
    if wanted.size == 0:
        return
    if np.any(np.diff(wanted) < 0) or wanted[0] < 0:
        raise ValueError("frame indices must be non-negative and non-decreasing")
    height, width = size
    container = _open(path)
    position, cursor = -1, 0
    try:
        stream = container.streams.video[0]
        stream.codec_context.thread_count = DECODER_THREADS
        stream.thread_type = "AUTO"
        tolerance = 0.5 / float(stream.average_rate or 30)
        if start_time > 0:
            container.seek(int(start_time / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            if start_time > 0 and frame.time is not None and frame.time < start_time - tolerance:
                continue
            position += 1
            if position < wanted[cursor]:
                continue
            image = frame.to_ndarray(width=width, height=height, format="rgb24", interpolation="AREA")
            while cursor < wanted.size and wanted[cursor] == position:
                yield image
                cursor += 1
            if cursor == wanted.size:
                return
    except av.FFmpegError as err:
        raise EgoXDataError(f"decoding failed: {err}", file=str(path), frame=position + 1, field=VIDEO_FIELD) from None
    finally:
        container.close()
    raise EgoXDataError(
        f"video ends after {position + 1} frames but frame {int(wanted[cursor])} is needed",
        file=str(path),
        frame=int(wanted[cursor]),
        field=VIDEO_FIELD,
    )
