"""Egocentric hand tracking -> EgoX ``human`` episodes, and the generic hand-tracking input format.

A :class:`HandTrackingEpisode` holds one recording in a gravity-aligned world frame: the head camera pose, each
tracked wrist's pose, fingertip positions and confidences, and the video. Every human source (EgoDex, the generic
npz/HDF5 format below, ...) is read into one and converted by :func:`human_frames`:

- F_u at each frame: origin at the camera, z = world up, x = the camera's viewing direction made horizontal;
- ``body_pose``: F_u relative to F_u at the episode's first frame (head egomotion);
- ``{side}_ee_pose``: the wrist in the current F_u; ``{side}_ee_keypoints``: the five fingertips (thumb, index,
  middle, ring, little) in the wrist frame;
- actions: the next EgoX frame's body pose, wrist pose (expressed in the current F_u) and fingertips;
  the last frame has no next frame, so its action is masked;
- masks: a wrist is valid when its confidence reaches the threshold and it projects inside the image in front of
  the camera; a fingertip additionally needs its own confidence and visibility;
- with ``retarget_hand`` (a robot of :data:`lerobot_egox.hand_retargeting.RETARGET_HANDS`): ``ee_joints``, the
  fingertips retargeted to that robot's hand joints (:mod:`lerobot_egox.hand_retargeting`), valid where the
  fingertips each joint moves are valid.

Generic format (one file per episode, ``.npz`` or ``.hdf5``/``.h5``; arrays as datasets, scalars and strings as
datasets or HDF5 attributes; ``N`` frames, world frame gravity aligned):

``camera_pose`` (N, 4, 4) world-from-camera; ``{left,right}_wrist_pose`` (N, 4, 4) world-from-wrist;
``{left,right}_keypoints`` (N, 21, 3) world points in the order of :data:`KEYPOINTS_21`; ``{left,right}_confidence``
(N,) or (N, 21) in [0, 1] (optional, default 1); ``fps``; ``task``; optional ``intrinsics`` (3, 3) pinhole matrix
at the video's resolution (without it only "in front of the camera" is checked), ``camera_convention``
(``opencv`` (default): x right, y down, z forward; or ``opengl``: x right, y up, looking along -z), ``world_up``
(3,) (default ``[0, 0, 1]``) and ``video`` (path relative to the file; default: the same name with ``.mp4``).
A side whose three keys are all absent is treated as never tracked.
"""

from __future__ import annotations

import argparse
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_converters.resampling import resample_indices
from lerobot_egox.dataset_converters.run import SourceEpisode
from lerobot_egox.dataset_converters.source_checks import (
    check_array,
    check_confidence_threshold,
    check_fps,
    check_output_values,
    check_regular_file,
    check_rigid,
    check_unit_interval,
)
from lerobot_egox.dataset_converters.sources import ConverterSource, SourceRead, register_source
from lerobot_egox.dataset_converters.video import VIDEO_FIELD, iter_frames, video_info
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.hand_retargeting import RETARGET_HANDS, hand_retargeter, retarget_settings

EMBODIMENT = "human"
KEYPOINTS_21 = (
    "wrist",
    *(f"thumb_{j}" for j in ("knuckle", "intermediate_base", "intermediate_tip", "tip")),
    *(
        f"{finger}_{j}"
        for finger in ("index", "middle", "ring", "little")
        for j in ("knuckle", "intermediate_base", "intermediate_tip", "tip")
    ),
)
FINGERTIP_INDICES = (4, 8, 12, 16, 20)  # thumb, index, middle, ring, little tips in KEYPOINTS_21
CAMERA_FORWARD = {"opencv": np.array([0.0, 0.0, 1.0]), "opengl": np.array([0.0, 0.0, -1.0])}
# Axis flips from a convention's camera frame to the OpenCV camera frame (used for projection).
_TO_OPENCV = {"opencv": np.array([1.0, 1.0, 1.0]), "opengl": np.array([1.0, -1.0, -1.0])}
MIN_FRONT_FRACTION = 0.5
DEFAULT_CONFIDENCE_THRESHOLD = 0.5


@dataclass
class HandTrackingEpisode:
    """One egocentric recording in a gravity-aligned world frame, over its ``N`` source frames.

    ``wrists[side]`` is (N, 4, 4) world-from-wrist, ``fingertips[side]`` (N, 5, 3) world points (thumb, index,
    middle, ring, little), ``wrist_confidence[side]`` (N,) and ``fingertip_confidence[side]`` (N, 5); a side that
    was never tracked is absent from all four dicts.
    """

    file: str
    video: Path
    fps: float
    task: str
    world_from_camera: np.ndarray
    wrists: dict[str, np.ndarray]
    fingertips: dict[str, np.ndarray]
    wrist_confidence: dict[str, np.ndarray]
    fingertip_confidence: dict[str, np.ndarray]
    intrinsics: np.ndarray | None = None
    camera_convention: str = "opencv"
    world_up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    @property
    def num_frames(self) -> int:
        return len(self.world_from_camera)

    def check(self) -> None:
        """Raise an EgoXDataError naming file, frame and field for inconsistent content."""
        n = self.num_frames
        check_array(self.world_from_camera, "camera_pose", (None, 4, 4), self.file)
        if n < 2:
            raise EgoXDataError(f"{n} frames; at least 2 are needed", file=self.file, field="camera_pose")
        check_rigid(self.world_from_camera, "camera_pose", self.file)
        if self.camera_convention not in CAMERA_FORWARD:
            raise EgoXDataError(
                f"unknown camera convention {self.camera_convention!r}; use one of {sorted(CAMERA_FORWARD)}",
                file=self.file,
                field="camera_convention",
            )
        check_fps(self.fps, self.file)
        if not self.task:
            raise EgoXDataError("empty task description", file=self.file, field="task")
        if not self.wrists:
            raise EgoXDataError("no hand is tracked", file=self.file, field="wrist_pose")
        for side in self.wrists:
            for name, value, shape in (
                (f"{side}_wrist_pose", self.wrists[side], (n, 4, 4)),
                (f"{side}_fingertips", self.fingertips[side], (n, 5, 3)),
                (f"{side}_wrist_confidence", self.wrist_confidence[side], (n,)),
                (f"{side}_fingertip_confidence", self.fingertip_confidence[side], (n, 5)),
            ):
                check_array(value, name, shape, self.file)
            check_rigid(self.wrists[side], f"{side}_wrist_pose", self.file)
        if self.intrinsics is not None:
            check_array(self.intrinsics, "intrinsics", (3, 3), self.file)
        check_array(self.world_up, "world_up", (3,), self.file)
        if not np.linalg.norm(self.world_up) > 0:
            raise EgoXDataError("the up direction is the zero vector", file=self.file, field="world_up")


def _project_visible(
    camera_from_world: np.ndarray, points: np.ndarray, convention: str, intrinsics: np.ndarray | None, hw: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """``(in_front, visible)`` booleans for ``(M, P, 3)`` world points seen by ``(M, 4, 4)`` cameras."""
    cam = geometry.transform_points(camera_from_world, points) * _TO_OPENCV[convention]
    in_front = cam[..., 2] > 1e-6
    if intrinsics is None:
        return in_front, in_front
    z = np.where(in_front, cam[..., 2], 1.0)
    u = intrinsics[0, 0] * cam[..., 0] / z + intrinsics[0, 1] * cam[..., 1] / z + intrinsics[0, 2]
    v = intrinsics[1, 1] * cam[..., 1] / z + intrinsics[1, 2]
    height, width = hw
    return in_front, in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def human_frames(
    episode: HandTrackingEpisode,
    image_size: tuple[int, int],
    confidence_threshold: float,
    retarget_hand: str | None = None,
) -> Iterator[dict]:
    """Yield the ``EgoXDatasetWriter.add_frame`` arguments of one human episode, resampled to ``layout.FPS``; with
    ``retarget_hand``, its ``ee_joints`` hold the fingertips retargeted to that robot's hand joints."""
    check_confidence_threshold(confidence_threshold)
    episode.check()
    num_video, video_h, video_w = video_info(episode.video)
    if num_video != episode.num_frames:
        raise EgoXDataError(
            f"video has {num_video} frames but the poses have {episode.num_frames}",
            file=str(episode.video),
            field=VIDEO_FIELD,
        )
    idx = resample_indices(episode.num_frames, episode.fps)
    world_from_camera = episode.world_from_camera[idx]
    camera_from_world = geometry.se3_inverse(world_from_camera)
    try:
        world_from_fu = geometry.gravity_aligned_frame(
            world_from_camera, CAMERA_FORWARD[episode.camera_convention], episode.world_up
        )
    except ValueError as err:
        raise EgoXDataError(str(err), file=episode.file, field="camera_pose") from None
    fu_from_world = geometry.se3_inverse(world_from_fu)
    body = fu_from_world[0] @ world_from_fu

    ee, tips, wrist_ok, tips_ok = {}, {}, {}, {}
    for side, world_from_wrist in episode.wrists.items():
        world_from_wrist = world_from_wrist[idx]
        world_tips = episode.fingertips[side][idx]
        ee[side] = world_from_wrist
        tips[side] = geometry.transform_points(geometry.se3_inverse(world_from_wrist), world_tips)
        points = np.concatenate([world_from_wrist[:, None, :3, 3], world_tips], axis=1)
        in_front, visible = _project_visible(
            camera_from_world, points, episode.camera_convention, episode.intrinsics, (video_h, video_w)
        )
        confident = np.concatenate(
            [episode.wrist_confidence[side][idx, None], episode.fingertip_confidence[side][idx]], axis=1
        )
        confident = confident >= confidence_threshold
        if confident[:, 0].any() and in_front[confident[:, 0], 0].mean() < MIN_FRONT_FRACTION:
            raise EgoXDataError(
                f"{side} wrist is behind the camera in {1 - in_front[confident[:, 0], 0].mean():.0%} of confident "
                f"frames under the {episode.camera_convention!r} camera convention; the convention is probably wrong",
                file=episode.file,
                field="camera_pose",
            )
        ok = confident & visible
        wrist_ok[side] = ok[:, 0]
        tips_ok[side] = ok[:, 1:] & ok[:, :1]

    if retarget_hand is not None:
        ee_joints, ee_joints_ok = hand_retargeter(retarget_hand).retarget_episode(tips, tips_ok)
    last = len(idx) - 1
    for k, image in enumerate(iter_frames(episode.video, idx, image_size)):
        state, state_valid = {"body_pose": body[k]}, {}
        if retarget_hand is not None:
            state["ee_joints"], state_valid["ee_joints"] = ee_joints[k], ee_joints_ok[k]
        action, action_valid = {"body_pose": body[k + 1] if k < last else None}, {}
        for side in layout.SIDES:
            for values, valid, t in ((state, state_valid, k), (action, action_valid, k + 1)):
                usable = side in ee and t <= last and wrist_ok[side][t]
                values[f"{side}_ee_pose"] = fu_from_world[k] @ ee[side][t] if usable else None
                values[f"{side}_ee_keypoints"] = tips[side][t] if usable else None
                if usable:
                    valid[f"{side}_ee_keypoints"] = np.repeat(tips_ok[side][t], 3)
        check_output_values(state, episode.file, int(idx[k]))
        check_output_values(action, episode.file, int(idx[k]))
        yield {
            "embodiment": EMBODIMENT,
            "image": image,
            "task": episode.task,
            "state": state,
            "action": action,
            "state_valid": state_valid,
            "action_valid": action_valid,
        }


class _Fields:
    """Uniform read access to the keys of an npz archive or an HDF5 file (datasets first, then attributes); a
    corrupt file or entry raises an EgoXDataError naming the file and the key."""

    def __init__(self, path: Path) -> None:
        self.path = path
        check_regular_file(path)
        try:
            if path.suffix == ".npz":
                self._npz, self._h5 = np.load(path, allow_pickle=False), None
            else:
                import h5py

                self._npz, self._h5 = None, h5py.File(path, "r")
        # zipfile raises NotImplementedError for a corrupt header that names an unknown zip version.
        except (OSError, ValueError, EOFError, NotImplementedError, zipfile.BadZipFile) as err:
            raise EgoXDataError(f"unreadable (corrupt or not {path.suffix}): {err}", file=str(path)) from None

    def get(self, name: str) -> Any:
        try:
            if self._npz is not None:
                return self._npz[name] if name in self._npz.files else None
            if name in self._h5:
                return self._h5[name][()]
            return self._h5.attrs.get(name)
        except Exception as err:  # numpy and h5py raise many kinds on corrupt bytes (even tokenize errors)
            raise EgoXDataError(
                f"unreadable entry (corrupt file?): {type(err).__name__}: {err}", file=str(self.path), field=name
            ) from None

    def text(self, name: str) -> str | None:
        value = self.get(name)
        if value is None:
            return None
        value = value.item() if isinstance(value, np.ndarray) and value.size == 1 else value
        if isinstance(value, bytes):
            try:
                return value.decode()
            except UnicodeDecodeError:
                raise EgoXDataError("text is not UTF-8", file=str(self.path), field=name) from None
        if not isinstance(value, str):
            raise EgoXDataError(f"must be a string, got {value!r}", file=str(self.path), field=name)
        return value

    def close(self) -> None:
        (self._npz or self._h5).close()


def load_hand_tracking(path: str | Path) -> HandTrackingEpisode:
    """Read one episode of the generic hand-tracking format (see the module docstring)."""
    path = Path(path)
    file = str(path)
    fields = _Fields(path)
    try:
        camera = check_array(fields.get("camera_pose"), "camera_pose", (None, 4, 4), file)
        n = len(camera)
        wrists, tips, wrist_conf, tip_conf = {}, {}, {}, {}
        for side in layout.SIDES:
            names = (f"{side}_wrist_pose", f"{side}_keypoints", f"{side}_confidence")
            values = [fields.get(name) for name in names]
            if all(v is None for v in values[:2]):
                continue
            wrists[side] = check_array(values[0], names[0], (n, 4, 4), file)
            keypoints = check_array(values[1], names[1], (n, len(KEYPOINTS_21), 3), file)
            tips[side] = keypoints[:, FINGERTIP_INDICES]
            confidence = np.ones(n) if values[2] is None else np.asarray(values[2])
            if confidence.shape == (n,):
                confidence = np.repeat(confidence[:, None], len(KEYPOINTS_21), axis=1)
            confidence = check_unit_interval(
                check_array(confidence, names[2], (n, len(KEYPOINTS_21)), file), names[2], file
            )
            wrist_conf[side] = confidence[:, 0]
            tip_conf[side] = confidence[:, FINGERTIP_INDICES]
        fps = fields.get("fps")
        if fps is None:
            raise EgoXDataError("missing", file=file, field="fps")
        fps = check_fps(fps, file)
        intrinsics = fields.get("intrinsics")
        world_up = fields.get("world_up")
        video = fields.text("video")
        return HandTrackingEpisode(
            file=file,
            video=path.parent / video if video else path.with_suffix(".mp4"),
            fps=fps,
            task=fields.text("task") or "",
            world_from_camera=camera,
            wrists=wrists,
            fingertips=tips,
            wrist_confidence=wrist_conf,
            fingertip_confidence=tip_conf,
            intrinsics=None if intrinsics is None else check_array(intrinsics, "intrinsics", (3, 3), file),
            camera_convention=fields.text("camera_convention") or "opencv",
            world_up=np.array([0.0, 0.0, 1.0]) if world_up is None else check_array(world_up, "world_up", (3,), file),
        )
    finally:
        fields.close()


GENERIC_SUFFIXES = (".npz", ".hdf5", ".h5")


def source_episodes(
    src: str | Path, image_size: tuple[int, int], confidence_threshold: float, retarget_hand: str | None = None
) -> list[SourceEpisode]:
    """Generic hand-tracking files (``src`` itself or every ``*.npz``/``*.hdf5``/``*.h5`` under it) as conversion
    inputs, named by their path relative to ``src``; ``retarget_hand`` as in :func:`human_frames`."""
    src = Path(src)
    check_confidence_threshold(confidence_threshold)
    if src.is_dir():
        paths, base = sorted(p for p in src.rglob("*") if p.suffix in GENERIC_SUFFIXES), src
    elif src.exists():
        paths, base = [check_regular_file(src)], src.parent
    else:
        raise FileNotFoundError(f"hand-tracking source {src} does not exist")
    return [
        SourceEpisode(
            name=str(path.relative_to(base)),
            frames=partial(_frames, path, image_size, confidence_threshold, retarget_hand),
        )
        for path in paths
    ]


def _frames(path: Path, image_size: tuple[int, int], threshold: float, retarget_hand: str | None) -> Iterator[dict]:
    return human_frames(load_hand_tracking(path), image_size, threshold, retarget_hand)


def _confidence_threshold(text: str) -> float:
    try:
        return check_confidence_threshold(float(text))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{err} ({text!r})") from None


def add_human_source_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every human source shares: ``--confidence_threshold`` and ``--retarget_hand``."""
    parser.add_argument(
        "--confidence_threshold",
        type=_confidence_threshold,
        default=DEFAULT_CONFIDENCE_THRESHOLD,
        help="tracking confidence in [0, 1] below which data is masked",
    )
    parser.add_argument(
        "--retarget_hand",
        choices=RETARGET_HANDS,
        default=None,
        help="also store the fingertips retargeted to this robot's hand joints as ee_joints",
    )


def human_source_settings(args: argparse.Namespace) -> dict:
    """What a human source's shared flags record in ``meta/egox.json``."""
    return {"confidence_threshold": args.confidence_threshold} | retarget_settings(args.retarget_hand)


def _read(args: argparse.Namespace, image_size: tuple[int, int]) -> SourceRead:
    episodes = source_episodes(args.src, image_size, args.confidence_threshold, args.retarget_hand)
    return SourceRead(episodes, human_source_settings(args))


register_source(
    ConverterSource(
        name="hand_tracking",
        help="generic hand-tracking npz/HDF5 + MP4 episodes",
        add_arguments=add_human_source_arguments,
        read=_read,
    )
)
