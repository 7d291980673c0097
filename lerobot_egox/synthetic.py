"""Small generated EgoX datasets for tests, benchmarks and the demo, written through the real writer.

Each episode is a smooth random trajectory of every slot the embodiment has; the action is the next frame's
state, and the image draws the end effectors where a pinhole camera at F_u sees them, so images carry
information about the state and a policy can learn from them.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_writer import EgoXDatasetWriter
from lerobot_egox.embodiments import EmbodimentSpec, get_embodiment

_SIDE_Y = {"left": 0.2, "right": -0.2}


def _rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation matrices from (T, 3) roll-pitch-yaw angles."""
    return geometry.rot_z(angles[:, 2]) @ geometry.rot_y(angles[:, 1]) @ geometry.rot_x(angles[:, 0])


def _smooth(rng: np.random.Generator, frames: int, dims: int, scale: float) -> np.ndarray:
    """(frames, dims) sums of a few random sinusoids."""
    t = np.linspace(0.0, 1.0, frames)[:, None]
    out = np.zeros((frames, dims))
    for _ in range(3):
        freq = rng.uniform(0.3, 1.5, dims)
        phase = rng.uniform(0, 2 * np.pi, dims)
        out += rng.uniform(0.3, 1.0, dims) * np.sin(2 * np.pi * freq * t + phase)
    return scale * out / 3


def _trajectory(spec: EmbodimentSpec, frames: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per-frame values of every state slot of ``spec`` (poses as 4x4)."""
    values: dict[str, np.ndarray] = {}
    moving_body = spec.body_pose_action
    body_xyz = _smooth(rng, frames, 3, 0.05 if moving_body else 0.0)
    body_rot = _rotation(_smooth(rng, frames, 3, 0.1 if moving_body else 0.0))
    values["body_pose"] = geometry.se3(body_rot, body_xyz - body_xyz[0])
    grasp = 0.5 + 0.5 * np.sin(np.linspace(0, 2 * np.pi * rng.uniform(0.5, 1.5), frames))
    for side in spec.sides:
        center = np.array([0.45, _SIDE_Y[side], -0.25])
        xyz = center + _smooth(rng, frames, 3, 0.12)
        rot = _rotation(np.array([0.0, 0.6, 0.0]) + _smooth(rng, frames, 3, 0.4))
        values[f"{side}_ee_pose"] = geometry.se3(rot, xyz)
        if spec.num_keypoints:
            base = np.stack([[0.08, 0.03 * (i - spec.num_keypoints / 2), 0.0] for i in range(spec.num_keypoints)])
            closing = np.array([-0.04, 0.0, -0.03]) * grasp[:, None, None]
            values[f"{side}_ee_keypoints"] = base[None] + closing
    if spec.joint_names:
        values["robot_joints"] = _smooth(rng, frames, len(spec.joint_names), 0.8)
    if spec.ee_joint_names:
        values["ee_joints"] = grasp[:, None] * rng.uniform(0.5, 1.2, len(spec.ee_joint_names))
    return values


def _lost_frames(rng: np.random.Generator, frames: int, fraction: float) -> np.ndarray:
    """A boolean (frames,) array with runs of lost frames covering about ``fraction`` of them."""
    lost = np.zeros(frames, dtype=bool)
    if fraction <= 0:
        return lost
    run = max(1, frames // 8)
    while lost.mean() < fraction:
        start = int(rng.integers(0, frames))
        lost[start : start + run] = True
    return lost


def _render(values: dict[str, np.ndarray], t: int, spec: EmbodimentSpec, image_size: tuple[int, int]) -> np.ndarray:
    """A top-left-origin RGB image with a square at each end effector's pinhole projection from F_u."""
    height, width = image_size
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = (40 + 30 * spec.id, 60, 90)
    focal = 0.9 * width
    for side, color in (("left", (230, 60, 60)), ("right", (60, 230, 60))):
        key = f"{side}_ee_pose"
        if key not in values:
            continue
        x, y, z = values[key][t, :3, 3]
        u = int(width / 2 - focal * y / x)
        v = int(height / 2 - focal * z / x)
        half = max(1, width // 16)
        image[max(v - half, 0) : max(v + half, 0), max(u - half, 0) : max(u + half, 0)] = color
    return image


def write_synthetic_dataset(
    root: str | Path,
    embodiments: Iterable[str] = ("xarm7",),
    episodes: int = 2,
    frames: int = 40,
    image_size: tuple[int, int] = (32, 32),
    seed: int = 0,
    repo_id: str | None = None,
    dropout: float = 0.0,
    use_videos: bool = True,
) -> Path:
    """Write ``episodes`` episodes of ``frames`` frames per embodiment and return the dataset root.

    With ``dropout`` > 0 each end effector is lost (its pose and keypoints marked invalid in state and action) in
    runs of frames covering about that fraction of the episode, as when a tracked hand leaves the view.
    ``use_videos=False`` stores the images as PNG in the parquet files instead of as video.
    """
    rng = np.random.default_rng(seed)
    with EgoXDatasetWriter(
        root,
        repo_id=repo_id,
        image_size=image_size,
        source="synthetic",
        settings={"seed": seed},
        use_videos=use_videos,
    ) as writer:
        for name in embodiments:
            spec = get_embodiment(name)
            action_slots = spec.slot_sizes(layout.ACTION_KEY)
            for _ in range(episodes):
                values = _trajectory(spec, frames + 1, rng)
                lost = {side: _lost_frames(rng, frames + 1, dropout) for side in spec.sides}
                for t in range(frames):
                    state = {slot: value[t] for slot, value in values.items()}
                    action = {slot: values[slot][t + 1] for slot in action_slots}
                    for side, frames_lost in lost.items():
                        for slot in (f"{side}_ee_pose", f"{side}_ee_keypoints"):
                            if frames_lost[t] and slot in state:
                                state[slot] = None
                            if frames_lost[t + 1] and slot in action:
                                action[slot] = None
                    writer.add_frame(
                        embodiment=name,
                        image=_render(values, t, spec, image_size),
                        task=f"synthetic motion of {name}",
                        state=state,
                        action=action,
                    )
                writer.save_episode()
    return Path(root)
