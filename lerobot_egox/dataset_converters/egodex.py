"""EgoDex recordings (Apple Vision Pro; ``<task>/<idx>.hdf5`` + ``<idx>.mp4``, 30 Hz) as hand-tracking episodes.

Per file: ``transforms/<joint>`` (N, 4, 4) world-from-joint (``transforms/camera`` is world-from-camera),
``confidences/<joint>`` (N,) in [0, 1] (absent in some older files: then every joint counts as confident),
``camera/intrinsic`` (3, 3), and the task text in the root attributes ``llm_description`` /
``llm_description2`` (chosen by ``which_llm_description``) or, in older files, ``description``. The world frame is
ARKit's: gravity aligned with y up. The camera frame is taken as OpenCV-like (x right, y down, z forward) by
default; the conversion refuses a file whose confident wrists fall behind the camera under the chosen convention.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from lerobot_egox import layout
from lerobot_egox.dataset_converters.hand_tracking import (
    CAMERA_FORWARD,
    HandTrackingEpisode,
    add_human_source_arguments,
    human_frames,
    human_source_settings,
)
from lerobot_egox.dataset_converters.run import SourceEpisode
from lerobot_egox.dataset_converters.source_checks import (
    check_array,
    check_confidence_threshold,
    check_regular_file,
    check_unit_interval,
)
from lerobot_egox.dataset_converters.sources import ConverterSource, SourceRead, register_source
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


def _text(value: object, path: Path, key: str) -> str:
    value = value.item() if isinstance(value, np.ndarray) and value.size == 1 else value
    if isinstance(value, bytes):
        try:
            value = value.decode()
        except UnicodeDecodeError:
            raise EgoXDataError("text is not UTF-8", file=str(path), field=key) from None
    if not isinstance(value, str):
        raise EgoXDataError(f"must be a string, got {value!r}", file=str(path), field=key)
    return value.strip()


def task_description(attrs: dict, path: Path) -> str:
    """The task text of an EgoDex file; the task folder name (underscores as spaces) when no attribute has one."""
    choice = attrs.get("which_llm_description")
    if choice is not None and np.asarray(choice).dtype.kind not in "iuf":
        raise EgoXDataError(f"must be 1 or 2, got {choice!r}", file=str(path), field="which_llm_description")
    keys = ["llm_description2", "llm_description"] if choice is not None and int(choice) == 2 else []
    for key in [*keys, "llm_description", "description"]:
        if key in attrs and _text(attrs[key], path, key):
            return _text(attrs[key], path, key)
    return path.parent.name.replace("_", " ")


def load_egodex(path: str | Path, camera_convention: str = "opencv", fps: float = EGODEX_FPS) -> HandTrackingEpisode:
    """Read one EgoDex HDF5 file (and locate its video) as a :class:`HandTrackingEpisode`."""
    import h5py

    path = check_regular_file(path)
    file = str(path)
    try:
        handle = h5py.File(path, "r")
    except OSError as err:
        raise EgoXDataError(f"unreadable HDF5 (corrupt or not HDF5): {err}", file=file) from None
    with handle:

        def read(name: str) -> np.ndarray | None:
            """The dataset ``name``, or None when absent; a corrupt entry or a group is an error naming it."""
            try:
                if name not in handle:
                    return None
                item = handle[name]
                if not isinstance(item, h5py.Dataset):
                    raise EgoXDataError("is a group, expected a dataset", file=file, field=name)
                return item[()]
            except (OSError, ValueError, TypeError, KeyError) as err:
                raise EgoXDataError(f"unreadable entry (corrupt file?): {err}", file=file, field=name) from None

        if not isinstance(handle.get("transforms"), h5py.Group):
            raise EgoXDataError("missing group", file=file, field="transforms")
        has_confidences = isinstance(handle.get("confidences"), h5py.Group)

        def transform(joint: str, n: int | None) -> np.ndarray:
            return check_array(read(f"transforms/{joint}"), f"transforms/{joint}", (n, 4, 4), file)

        def confidence(joint: str, n: int) -> np.ndarray:
            if not has_confidences:
                return np.ones(n)
            name = f"confidences/{joint}"
            return check_unit_interval(check_array(read(name), name, (n,), file), name, file)

        camera = transform("camera", None)
        n = len(camera)
        wrists, tips, wrist_conf, tip_conf = {}, {}, {}, {}
        for side in layout.SIDES:
            wrists[side] = transform(f"{side}Hand", n)
            tips[side] = np.stack([transform(f"{side}{j}", n)[:, :3, 3] for j in FINGERTIP_JOINTS], axis=1)
            wrist_conf[side] = confidence(f"{side}Hand", n)
            tip_conf[side] = np.stack([confidence(f"{side}{j}", n) for j in FINGERTIP_JOINTS], axis=1)
        intrinsics = read("camera/intrinsic")
        try:
            attrs = dict(handle.attrs)
        except (OSError, ValueError, TypeError) as err:
            raise EgoXDataError(f"unreadable attributes (corrupt file?): {err}", file=file, field="attrs") from None
        return HandTrackingEpisode(
            file=file,
            video=path.with_suffix(".mp4"),
            fps=fps,
            task=task_description(attrs, path),
            world_from_camera=camera,
            wrists=wrists,
            fingertips=tips,
            wrist_confidence=wrist_conf,
            fingertip_confidence=tip_conf,
            intrinsics=None if intrinsics is None else check_array(intrinsics, "camera/intrinsic", (3, 3), file),
            camera_convention=camera_convention,
            world_up=WORLD_UP,
        )


def source_episodes(
    src: str | Path,
    image_size: tuple[int, int],
    confidence_threshold: float,
    camera_convention: str = "opencv",
    retarget_hand: str | None = None,
) -> list[SourceEpisode]:
    """The EgoDex files under ``src`` as conversion inputs, named by their path relative to ``src``; with
    ``retarget_hand``, the fingertips are also retargeted to that robot's hand joints (``ee_joints``)."""
    src = Path(src)
    check_confidence_threshold(confidence_threshold)
    return [
        SourceEpisode(
            name=str(path.relative_to(src)),
            frames=partial(_frames, path, image_size, confidence_threshold, camera_convention, retarget_hand),
        )
        for path in find_episodes(src)
    ]


def _frames(
    path: Path, image_size: tuple[int, int], threshold: float, camera_convention: str, retarget_hand: str | None
) -> Iterator[dict]:
    return human_frames(load_egodex(path, camera_convention), image_size, threshold, retarget_hand)


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    add_human_source_arguments(parser)
    parser.add_argument(
        "--camera_convention",
        choices=sorted(CAMERA_FORWARD),
        default="opencv",
        help="camera frame of the recordings: opencv (x right, y down, z forward) or opengl (y up, looking along -z)",
    )


def _read(args: argparse.Namespace, image_size: tuple[int, int]) -> SourceRead:
    episodes = source_episodes(
        args.src, image_size, args.confidence_threshold, args.camera_convention, args.retarget_hand
    )
    return SourceRead(episodes, human_source_settings(args) | {"camera_convention": args.camera_convention})


register_source(ConverterSource(name="egodex", help="EgoDex HDF5 + MP4 tree", add_arguments=_add_arguments, read=_read))
