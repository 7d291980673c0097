"""EgoDex recordings (Apple Vision Pro; ``<task>/<idx>.hdf5`` + ``<idx>.mp4``, 30 Hz) as hand-tracking episodes.

Per file: ``transforms/<joint>`` (N, 4, 4) world-from-joint (``transforms/camera`` is world-from-camera),
``confidences/<joint>`` (N,) in [0, 1] (absent in some older files: then every joint counts as confident),
``camera/intrinsic`` (3, 3), and the task text in the root attributes ``llm_description`` /
``llm_description2`` (chosen by ``which_llm_description``) or, in older files, ``description``. The world frame is
ARKit's: gravity aligned with y up. The camera frame is taken as OpenCV-like (x right, y down, z forward) by
default; the conversion refuses a file whose confident wrists fall behind the camera under the chosen convention.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from lerobot_egox import layout
from lerobot_egox.dataset_converters.hand_tracking import HandTrackingEpisode, check_array, human_frames
from lerobot_egox.dataset_converters.run import SourceEpisode
from lerobot_egox.errors import EgoXDataError

EGODEX_FPS = 30.0
WORLD_UP = np.array([0.0, 1.0, 0.0])
FINGERTIP_JOINTS = ("ThumbTip", "IndexFingerTip", "MiddleFingerTip", "RingFingerTip", "LittleFingerTip")


def find_episodes(src: str | Path) -> list[Path]:
    """Every ``*.hdf5`` under ``src`` (any depth), sorted; the videos are their ``.mp4`` siblings."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"EgoDex source {src} is not a directory")
    return sorted(src.rglob("*.hdf5"))


def _text(value: object) -> str:
    value = value.item() if isinstance(value, np.ndarray) else value
    return (value.decode() if isinstance(value, bytes) else str(value)).strip()


def task_description(attrs: dict, path: Path) -> str:
    """The task text of an EgoDex file; the task folder name (underscores as spaces) when no attribute has one."""
    choice = attrs.get("which_llm_description")
    keys = ["llm_description2", "llm_description"] if choice is not None and int(choice) == 2 else []
    for key in [*keys, "llm_description", "description"]:
        if key in attrs and _text(attrs[key]):
            return _text(attrs[key])
    return path.parent.name.replace("_", " ")


def load_egodex(path: str | Path, camera_convention: str = "opencv", fps: float = EGODEX_FPS) -> HandTrackingEpisode:
    """Read one EgoDex HDF5 file (and locate its video) as a :class:`HandTrackingEpisode`."""
    import h5py

    path = Path(path)
    file = str(path)
    try:
        handle = h5py.File(path, "r")
    except OSError as err:
        raise EgoXDataError(f"unreadable HDF5: {err}", file=file) from None
    with handle:
        transforms = handle.get("transforms")
        if transforms is None:
            raise EgoXDataError("missing group", file=file, field="transforms")
        confidences = handle.get("confidences")

        def transform(joint: str, n: int | None) -> np.ndarray:
            return check_array(
                transforms[joint][()] if joint in transforms else None, f"transforms/{joint}", (n, 4, 4), file
            )

        def confidence(joint: str, n: int) -> np.ndarray:
            if confidences is None:
                return np.ones(n)
            value = confidences[joint][()] if joint in confidences else None
            return check_array(value, f"confidences/{joint}", (n,), file)

        camera = transform("camera", None)
        n = len(camera)
        wrists, tips, wrist_conf, tip_conf = {}, {}, {}, {}
        for side in layout.SIDES:
            wrists[side] = transform(f"{side}Hand", n)
            tips[side] = np.stack([transform(f"{side}{j}", n)[:, :3, 3] for j in FINGERTIP_JOINTS], axis=1)
            wrist_conf[side] = confidence(f"{side}Hand", n)
            tip_conf[side] = np.stack([confidence(f"{side}{j}", n) for j in FINGERTIP_JOINTS], axis=1)
        intrinsics = handle.get("camera/intrinsic")
        return HandTrackingEpisode(
            file=file,
            video=path.with_suffix(".mp4"),
            fps=fps,
            task=task_description(dict(handle.attrs), path),
            world_from_camera=camera,
            wrists=wrists,
            fingertips=tips,
            wrist_confidence=wrist_conf,
            fingertip_confidence=tip_conf,
            intrinsics=None if intrinsics is None else check_array(intrinsics[()], "camera/intrinsic", (3, 3), file),
            camera_convention=camera_convention,
            world_up=WORLD_UP,
        )


def source_episodes(
    src: str | Path, image_size: tuple[int, int], confidence_threshold: float, camera_convention: str = "opencv"
) -> list[SourceEpisode]:
    """The EgoDex files under ``src`` as conversion inputs, named by their path relative to ``src``."""
    src = Path(src)
    return [
        SourceEpisode(
            name=str(path.relative_to(src)),
            frames=partial(_frames, path, image_size, confidence_threshold, camera_convention),
        )
        for path in find_episodes(src)
    ]


def _frames(path: Path, image_size: tuple[int, int], threshold: float, camera_convention: str) -> Iterator[dict]:
    return human_frames(load_egodex(path, camera_convention), image_size, threshold)
