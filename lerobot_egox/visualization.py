"""Rerun recordings of EgoX episodes: the main camera, F_u and end-effector frames, keypoints, targets and masks.

Entities (timelines ``frame_index`` and ``time``):

- ``camera/main``: the main camera image;
- ``world``: F_u at the episode's first frame (forward-left-up axes); ``world/body``: the current F_u (the body
  pose); ``world/body/{side}_ee``: the EE pose in the current F_u, with ``.../keypoints`` in the EE frame;
- ``world/targets/body`` and ``world/body/targets/{side}_ee`` (with ``.../keypoints``): the action targets;
- ``masks/state/<slot>`` and ``masks/action/<slot>``: the fraction of the slot's dimensions that are valid;
- ``state/robot_joints`` and ``state/ee_joints``: joint configurations; ``embodiment`` (text) and
  ``embodiment/id``; ``task`` (text, when it changes).

A masked pose or keypoint set is cleared, so what is drawn is exactly what is valid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_converters.lerobot_source import LeRobotSource
from lerobot_egox.embodiments import EmbodimentSpec, embodiment_by_id

AXIS_LENGTH = 0.05
TARGET_COLOR = (255, 140, 0)
KEYPOINT_COLOR = (40, 160, 255)


def _log_pose(rec: rr.RecordingStream, path: str, pose9: np.ndarray, valid: bool) -> None:
    if not valid:
        rec.log(path, rr.Clear(recursive=True))
        return
    rotation = geometry.matrix_from_rot6d(pose9[3:9])
    rec.log(path, rr.Transform3D(translation=pose9[:3], mat3x3=rotation), rr.TransformAxes3D(AXIS_LENGTH))


def _log_keypoints(
    rec: rr.RecordingStream, path: str, values: np.ndarray, mask: np.ndarray, spec: EmbodimentSpec, color: tuple
) -> None:
    points = values[: 3 * spec.num_keypoints].reshape(-1, 3)
    valid = mask[: 3 * spec.num_keypoints].reshape(-1, 3).all(axis=1)
    if not valid.any():
        rec.log(path, rr.Clear(recursive=False))
        return
    labels = [name for name, ok in zip(spec.keypoint_names, valid, strict=True) if ok]
    rec.log(path, rr.Points3D(points[valid], colors=color, radii=0.006, labels=labels))


def log_vector(
    rec: rr.RecordingStream,
    vector: layout.Vector,
    values: np.ndarray,
    mask: np.ndarray,
    spec: EmbodimentSpec,
    base: str,
) -> None:
    """Log the poses, keypoints, joints and slot masks of one frame's ``observation.state`` or ``action`` (``base``
    prefixes the EE entities: ``""`` for the state, ``"targets/"`` for the action)."""
    sizes = spec.slot_sizes(vector.key)
    target = vector.key == layout.ACTION_KEY
    kind = "action" if target else "state"
    for name, size in sizes.items():
        sl = vector.offsets[name]
        slot_values, slot_mask = values[sl][:size], mask[sl][:size]
        rec.log(f"masks/{kind}/{name}", rr.Scalars(float(slot_mask.mean())))
        slot = vector.slot(name)
        if name == "body_pose":
            _log_pose(rec, "world/targets/body" if target else "world/body", slot_values, bool(slot_mask.all()))
        elif slot.kind == "pose":
            _log_pose(rec, f"world/body/{base}{name.removesuffix('_pose')}", slot_values, bool(slot_mask.all()))
        elif slot.kind == "keypoints":
            path = f"world/body/{base}{name.removesuffix('_keypoints')}/keypoints"
            _log_keypoints(rec, path, slot_values, slot_mask, spec, TARGET_COLOR if target else KEYPOINT_COLOR)
        elif slot.kind == "joints":
            rec.log(f"state/{name}", rr.Scalars(slot_values))


def log_episode(rec: rr.RecordingStream, root: str | Path, episode: int) -> int:
    """Log one episode of the EgoX dataset at ``root`` to ``rec``; returns the number of frames logged."""
    source = LeRobotSource(root)
    if not 0 <= episode < source.meta.total_episodes:
        raise ValueError(f"{root}: episode {episode} does not exist ({source.meta.total_episodes} episodes)")
    keys = [layout.STATE_KEY, layout.ACTION_KEY, layout.STATE_MASK_KEY, layout.ACTION_MASK_KEY]
    rows = source.columns(episode, [*keys, layout.EMBODIMENT_ID_KEY])
    state, action, state_mask, action_mask = (np.stack(rows[k]).astype(np.float64) for k in keys)
    ids = np.asarray(rows[layout.EMBODIMENT_ID_KEY]).reshape(len(state), -1)[:, 0]
    image_size = tuple(source.meta.features[layout.IMAGE_KEY]["shape"][:2])
    rec.log("world", rr.ViewCoordinates.FLU, rr.TransformAxes3D(2 * AXIS_LENGTH), static=True)
    images = source.frames(episode, layout.IMAGE_KEY, np.arange(len(state)), image_size, rows)
    last_task = last_id = None
    for t, image in enumerate(images):
        rec.set_time("frame_index", sequence=t)
        rec.set_time("time", duration=t / source.meta.fps)
        rec.log("camera/main", rr.Image(image))
        spec = embodiment_by_id(int(ids[t]))
        if spec.id != last_id:
            rec.log("embodiment", rr.TextLog(f"{spec.name} (id {spec.id}): {spec.description}"))
            last_id = spec.id
        rec.log("embodiment/id", rr.Scalars(float(spec.id)))
        task = source.tasks[int(rows["task_index"][t])]
        if task != last_task:
            rec.log("task", rr.TextLog(task))
            last_task = task
        log_vector(rec, layout.STATE, state[t], state_mask[t], spec, "")
        log_vector(rec, layout.ACTION, action[t], action_mask[t], spec, "targets/")
    return len(state)


def record_episode(root: str | Path, episode: int, save: str | Path | None = None) -> rr.RecordingStream:
    """A recording of one episode, streamed to the ``.rrd`` file ``save`` when given (else kept in memory)."""
    rec = rr.RecordingStream("egox", recording_id=f"{Path(root).name}-episode-{episode}")
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save))
    else:
        rec.memory_recording()
    log_episode(rec, root, episode)
    rec.flush()
    return rec
