"""Builders of small human recordings with known geometry: EgoDex-layout HDF5 and generic npz files plus real MP4s.

The scene, in ARKit's world frame (y up): a head camera at 1.6 m moves along world x and yaws left by
``YAW_RATE`` rad per frame while pitched ``PITCH`` down. Each wrist sits at a known position in the current F_u
with a known orientation; fingertips sit at known offsets in the wrist frame. So the expected EgoX values are
the known F_u quantities, written down independently of the code under test.
"""

from __future__ import annotations

from pathlib import Path

import av
import h5py
import numpy as np

from lerobot_egox import geometry
from lerobot_egox.dataset_converters.hand_tracking import FINGERTIP_INDICES, KEYPOINTS_21

SRC_FPS = 30
NUM_FRAMES = 40
VIDEO_HW = (120, 160)
INTRINSICS = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 60.0], [0.0, 0.0, 1.0]])
YAW_RATE = 0.02
STEP_X = 0.01
PITCH = np.deg2rad(30.0)
WRIST_FU = {"left": np.array([0.4, 0.1, -0.2]), "right": np.array([0.4, -0.1, -0.2])}
TIPS_WRIST = np.array([[0.03, 0.04, 0.0], [0.09, 0.02, 0.0], [0.1, 0.0, 0.0], [0.09, -0.02, 0.0], [0.07, -0.04, 0.0]])
LEFT_OUT_OF_VIEW = range(10, 16)  # source frames where the left wrist is far to the left, outside the image
RIGHT_LOW_CONFIDENCE = range(20, 24)  # source frames with right wrist confidence 0.1
INDEX_TIP_LOW_CONFIDENCE = range(30, 34)  # source frames with a low right index-tip confidence
EGODEX_FINGERTIPS = ("ThumbTip", "IndexFingerTip", "MiddleFingerTip", "RingFingerTip", "LittleFingerTip")


def wrist_rotation_fu(i: int) -> np.ndarray:
    """Known wrist orientation in F_u: a roll about x that changes with time (columns = wrist axes in F_u)."""
    c, s = np.cos(0.5 + 0.01 * i), np.sin(0.5 + 0.01 * i)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def wrist_position_fu(side: str, i: int) -> np.ndarray:
    if side == "left" and i in LEFT_OUT_OF_VIEW:
        return np.array([0.1, 0.6, -0.2])
    return WRIST_FU[side] + np.array([0.002 * i, 0.0, 0.001 * i])


def scene(num_frames: int = NUM_FRAMES, tips_wrist: np.ndarray | dict[str, np.ndarray] = TIPS_WRIST) -> dict:
    """World-frame arrays (y up) of the known scene: camera (OpenCV axes), wrists, fingertips, F_u rotations.
    ``tips_wrist`` are the fingertips in the wrist frame, (5, 3) for every frame or (num_frames, 5, 3), or a dict
    of those by side."""
    per_side = tips_wrist if isinstance(tips_wrist, dict) else {"left": tips_wrist, "right": tips_wrist}
    per_side = {side: np.broadcast_to(tips, (num_frames, 5, 3)) for side, tips in per_side.items()}
    camera, fu, wrists, tips = [], [], {"left": [], "right": []}, {"left": [], "right": []}
    for i in range(num_frames):
        origin = np.array([STEP_X * i, 1.6, 0.0])
        yaw = geometry.rot_y(YAW_RATE * i)
        # F_u axes in the world: x forward (initially world -z), y left (initially world -x), z up (world y).
        r_world_fu = yaw @ np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
        forward, left, up = r_world_fu.T
        pitched_forward = np.cos(PITCH) * forward - np.sin(PITCH) * up
        right = -left
        down = np.cross(pitched_forward, right)
        t = np.eye(4)
        t[:3, :3] = np.stack([right, down, pitched_forward], axis=1)
        t[:3, 3] = origin
        camera.append(t)
        fu.append(r_world_fu)
        for side in ("left", "right"):
            w = np.eye(4)
            w[:3, :3] = r_world_fu @ wrist_rotation_fu(i)
            w[:3, 3] = origin + r_world_fu @ wrist_position_fu(side, i)
            wrists[side].append(w)
            tips[side].append(w[:3, :3] @ per_side[side][i].T + w[:3, 3:4])
    return {
        "camera": np.array(camera),
        "r_world_fu": np.array(fu),
        "wrists": {s: np.array(v) for s, v in wrists.items()},
        "tips": {s: np.array(v).transpose(0, 2, 1) for s, v in tips.items()},
    }


def confidences(num_frames: int = NUM_FRAMES) -> dict[str, np.ndarray]:
    """EgoDex joint name -> (N,) confidence of the known scene."""
    out = {}
    for side in ("left", "right"):
        out[f"{side}Hand"] = np.full(num_frames, 0.9)
        for joint in EGODEX_FINGERTIPS:
            out[f"{side}{joint}"] = np.full(num_frames, 0.9)
    out["rightHand"][[i for i in RIGHT_LOW_CONFIDENCE if i < num_frames]] = 0.1
    out["rightIndexFingerTip"][[i for i in INDEX_TIP_LOW_CONFIDENCE if i < num_frames]] = 0.2
    return out


def write_mp4(path: Path, num_frames: int, hw: tuple[int, int] = VIDEO_HW, fps: int = SRC_FPS) -> None:
    """A real H.264 MP4 whose frame i is uniformly gray at level ``5 * i`` (so frame selection can be checked)."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = hw
        stream.pix_fmt = "yuv420p"
        for i in range(num_frames):
            image = np.full((*hw, 3), min(5 * i, 255), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_egodex_episode(
    directory: Path,
    index: int = 0,
    num_frames: int = NUM_FRAMES,
    video_frames: int | None = None,
    with_confidences: bool = True,
    description: str | bytes = b"put the cup on the saucer",
    corrupt: dict | None = None,
    tips_wrist: np.ndarray | dict[str, np.ndarray] = TIPS_WRIST,
) -> Path:
    """Write ``<directory>/<index>.hdf5`` + ``.mp4`` of the known scene (fingertips ``tips_wrist`` as in
    :func:`scene`); ``corrupt`` maps a dataset path to a function modifying its array (or to None to drop it)."""
    directory.mkdir(parents=True, exist_ok=True)
    data = scene(num_frames, tips_wrist)
    arrays = {"transforms/camera": data["camera"], "camera/intrinsic": INTRINSICS}
    for side in ("left", "right"):
        arrays[f"transforms/{side}Hand"] = data["wrists"][side]
        for k, joint in enumerate(EGODEX_FINGERTIPS):
            t = np.repeat(np.eye(4)[None], num_frames, axis=0)
            t[:, :3, 3] = data["tips"][side][:, k]
            arrays[f"transforms/{side}{joint}"] = t
        arrays[f"transforms/{side}Forearm"] = data["wrists"][side]  # an unused joint, as in real files
    if with_confidences:
        arrays.update({f"confidences/{k}": v for k, v in confidences(num_frames).items()})
    for name, change in (corrupt or {}).items():
        arrays[name] = None if change is None else change(arrays[name].copy())
    path = directory / f"{index}.hdf5"
    with h5py.File(path, "w") as f:
        for name, value in arrays.items():
            if value is not None:
                f.create_dataset(name, data=value.astype(np.float32))
        f.attrs["llm_description"] = description
        f.attrs["which_llm_description"] = 1
    write_mp4(path.with_suffix(".mp4"), num_frames if video_frames is None else video_frames)
    return path


# The generic format's default world is z up: rotate the y-up scene so world y becomes z.
Y_UP_TO_Z_UP = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def generic_arrays(sides: tuple[str, ...] = ("left", "right")) -> dict[str, np.ndarray]:
    """The known scene in the generic hand-tracking format (world z up; index-tip confidence 0.1 in frames 5-7)."""
    data = scene()
    arrays = {"camera_pose": Y_UP_TO_Z_UP @ data["camera"], "intrinsics": INTRINSICS, "fps": np.array(30.0)}
    for side in sides:
        wrist = Y_UP_TO_Z_UP @ data["wrists"][side]
        keypoints = np.repeat(wrist[:, None, :3, 3], len(KEYPOINTS_21), axis=1) + 0.01  # non-tip joints: anywhere
        tips = np.einsum("ij,nkj->nki", Y_UP_TO_Z_UP[:3, :3], data["tips"][side])
        keypoints[:, FINGERTIP_INDICES] = tips
        keypoints[:, 0] = wrist[:, :3, 3]
        confidence = np.full((NUM_FRAMES, len(KEYPOINTS_21)), 0.8)
        confidence[5:8, 8] = 0.1  # index tip of frames 5-7
        arrays |= {f"{side}_wrist_pose": wrist, f"{side}_keypoints": keypoints, f"{side}_confidence": confidence}
    return arrays


def write_npz(path: Path, **overrides) -> Path:
    """A generic-format ``.npz`` episode of the known scene (z up) and its MP4; ``None`` overrides drop a key."""
    arrays = generic_arrays() | {"task": np.array("fold the towel")} | overrides
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    write_mp4(path.with_suffix(".mp4"), NUM_FRAMES)
    return path
