"""Writing EgoX datasets: per-embodiment modality dicts in, a contract-conforming LeRobotDataset out.

The writer fills the EgoX layout from the slots an embodiment has, zeros and masks everything else, checks every
value (shape, finiteness, valid rotations), accumulates per-embodiment statistics over valid dimensions, and
writes into a hidden sibling directory that is renamed onto ``root`` only when the dataset is complete. A run that
fails part-way leaves nothing under ``root``.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from lerobot_egox import geometry, layout
from lerobot_egox.egox_meta import build_egox_meta
from lerobot_egox.embodiments import EmbodimentSpec, get_embodiment
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.scheduling import keep_scheduling_policy
from lerobot_egox.statistics import RunningStats

ROTATION_TOLERANCE = 1e-3
FLOAT32_MAX = float(np.finfo(np.float32).max)
# The AV1 encoder prints a page of configuration on every episode unless told otherwise; keep errors.
os.environ.setdefault("SVT_LOG", "1")

SlotValues = dict[str, Any]
SlotValidity = dict[str, bool | np.ndarray] | None


def _flatten_slot(kind: str, value: Any, size: int, spec: EmbodimentSpec, field: str, where: dict) -> np.ndarray:
    """One slot's value as a flat float64 vector of ``size``, converting 4x4 poses and (K, 3) keypoints."""
    array = np.asarray(value, dtype=np.float64)
    if kind == "pose" and array.shape == (4, 4):
        if np.all(np.isfinite(array)):
            error = float(geometry.rotation_error(array[:3, :3]))
            if error > ROTATION_TOLERANCE or np.abs(array[3] - [0, 0, 0, 1]).max() > ROTATION_TOLERANCE:
                raise EgoXDataError(f"not a rigid transform (rotation error {error:.3g})", field=field, **where)
        return geometry.pose9_from_transform(array)
    if kind == "keypoints" and array.shape == (spec.num_keypoints, 3):
        return array.reshape(-1)
    if array.shape != (size,):
        accepted = {"pose": "(4, 4) or (9,)", "keypoints": f"({spec.num_keypoints}, 3) or ({size},)"}.get(
            kind, f"({size},)"
        )
        raise EgoXDataError(f"shape {array.shape}, expected {accepted} for {spec.name}", field=field, **where)
    return array


def _validity(valid: bool | np.ndarray, size: int, field: str, where: dict) -> np.ndarray:
    flags = np.asarray(valid)
    if flags.shape == ():
        return np.full(size, bool(flags))
    if flags.shape != (size,):
        raise EgoXDataError(f"validity has shape {flags.shape}, expected () or ({size},)", field=field, **where)
    return flags.astype(bool)


def fill_vector(
    vector: layout.Vector, spec: EmbodimentSpec, values: SlotValues, valid: SlotValidity, where: dict
) -> tuple[np.ndarray, np.ndarray]:
    """Fill ``observation.state`` or ``action`` from an embodiment's slot values: ``(values, mask)`` float32, with
    masked entries 0. Raises :class:`EgoXDataError` naming the field for any slot or value that breaks the contract."""
    sizes = spec.slot_sizes(vector.key)
    retargeted = {name: vector.slot(name).size for name in spec.retargeted_state_slots if name in vector.offsets}
    valid = valid or {}
    layout_slots = {slot.name for slot in vector.slots}
    for name in [*values, *valid]:
        if name not in sizes and name not in retargeted:
            reason = (
                f"slot {name!r} is not filled by embodiment {spec.name!r} (it fills {sorted(sizes)})"
                if name in layout_slots
                else f"unknown slot {name!r}; {vector.key} slots are {sorted(layout_slots)}"
            )
            raise EgoXDataError(reason, field=f"{vector.key}.{name}", **where)
    missing = sorted(set(sizes) - set(values))
    if missing:
        raise EgoXDataError(
            f"missing slots {missing} of embodiment {spec.name!r} (pass None for an invalid slot)",
            field=vector.key,
            **where,
        )
    out = np.zeros(vector.size, dtype=np.float32)
    mask = np.zeros(vector.size, dtype=np.float32)
    for name, size in (sizes | retargeted).items():
        field = f"{vector.key}.{name}"
        if values.get(name) is None:
            continue
        slot = vector.slot(name)
        flat = _flatten_slot(slot.kind, values[name], size, spec, field, where)
        flags = _validity(valid.get(name, True), size, field, where)
        with np.errstate(over="ignore"):  # a value beyond float32's range becomes inf here and is refused below
            stored = flat.astype(np.float32)
        bad = flags & ~np.isfinite(stored)
        if bad.any():
            dims = [slot.dim_names[i] for i in np.flatnonzero(bad)]
            raise EgoXDataError(
                f"non-finite values in valid dimensions {dims} as stored in float32 (given {flat[bad].tolist()}; "
                f"float32 holds magnitudes up to {FLOAT32_MAX:.3g})",
                field=field,
                **where,
            )
        if slot.kind == "pose" and flags[3:9].all():
            error = float(geometry.rot6d_error(flat[3:9]))
            if error > ROTATION_TOLERANCE:
                raise EgoXDataError(f"6D rotation is not orthonormal (error {error:.3g})", field=field, **where)
        start = vector.offsets[name].start
        out[start : start + size] = np.where(flags, stored, 0.0)
        mask[start : start + size] = flags
    return out, mask


class EgoXDatasetWriter:
    """Writes one EgoX dataset (any mix of embodiments) on top of ``LeRobotDataset.create/add_frame/save_episode``.

    Use as a context manager: a normal exit finalizes and moves the dataset onto ``root``; an exception discards
    it. ``source`` and ``settings`` describe where the data came from and go into ``meta/egox.json``.
    """

    def __init__(
        self,
        root: str | Path,
        repo_id: str | None = None,
        image_size: tuple[int, int] = layout.DEFAULT_IMAGE_SIZE,
        source: str = "unspecified",
        settings: dict | None = None,
        use_videos: bool = True,
        overwrite: bool = False,
    ) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root = Path(root).absolute()
        if self.root.exists() and not overwrite:
            raise FileExistsError(f"{self.root} already exists; choose another root or pass overwrite=True")
        self.repo_id = repo_id or f"local/{self.root.name}"
        self.image_size = (int(image_size[0]), int(image_size[1]))
        if use_videos and min(self.image_size) < layout.MIN_VIDEO_SIZE:
            raise ValueError(
                f"image size {self.image_size} is below {layout.MIN_VIDEO_SIZE} pixels, which the video encoder "
                "cannot encode; use a larger size or use_videos=False"
            )
        self.source, self.settings, self.overwrite = source, dict(settings or {}), overwrite
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self._staging = self.root.parent / f".{self.root.name}.partial-{uuid.uuid4().hex[:8]}"
        self.dataset = LeRobotDataset.create(
            self.repo_id,
            fps=layout.FPS,
            features=layout.features(self.image_size, use_videos),
            root=self._staging,
            robot_type=layout.ROBOT_TYPE,
            use_videos=use_videos,
        )
        self._stats: dict[str, dict[str, RunningStats]] = {}
        self._episodes: dict[str, dict[str, int]] = {}
        self._episode_index = 0
        self._reset_episode()
        self._closed = False

    def _reset_episode(self) -> None:
        self._episode_embodiment: str | None = None
        self._episode_rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    @property
    def num_episodes(self) -> int:
        return self._episode_index

    def add_frame(
        self,
        *,
        embodiment: str,
        image: np.ndarray,
        task: str,
        state: SlotValues,
        action: SlotValues,
        state_valid: SlotValidity = None,
        action_valid: SlotValidity = None,
    ) -> None:
        """Add one frame of the current episode. Slot values: poses (4, 4) or (9,), keypoints (K, 3) or (3K,),
        joints (n,); ``None`` marks a slot invalid for this frame, as does ``False`` (or a per-dimension bool
        array) in ``state_valid`` / ``action_valid``."""
        where = {"episode": self._episode_index, "frame": len(self._episode_rows)}
        try:
            spec = get_embodiment(embodiment)
        except ValueError as err:
            raise EgoXDataError(str(err), field=layout.EMBODIMENT_ID_KEY, **where) from None
        if self._episode_embodiment not in (None, embodiment):
            raise EgoXDataError(
                f"embodiment {embodiment!r} in an episode of {self._episode_embodiment!r}; one embodiment per episode",
                field=layout.EMBODIMENT_ID_KEY,
                **where,
            )
        if not isinstance(task, str) or not task:
            raise EgoXDataError("task must be a non-empty string", field="task", **where)
        image = np.asarray(image)
        expected = (*self.image_size, 3)
        if image.dtype != np.uint8 or image.shape != expected:
            raise EgoXDataError(
                f"image {image.dtype} {image.shape}, expected uint8 {expected}", field=layout.IMAGE_KEY, **where
            )
        state_vec, state_mask = fill_vector(layout.STATE, spec, state, state_valid, where)
        action_vec, action_mask = fill_vector(layout.ACTION, spec, action, action_valid, where)
        self.dataset.add_frame(
            {
                layout.IMAGE_KEY: image,
                layout.STATE_KEY: state_vec,
                layout.ACTION_KEY: action_vec,
                layout.STATE_MASK_KEY: state_mask,
                layout.ACTION_MASK_KEY: action_mask,
                layout.EMBODIMENT_ID_KEY: np.array([spec.id], dtype=np.int64),
                "task": task,
            }
        )
        self._episode_embodiment = embodiment
        self._episode_rows.append((state_vec, state_mask, action_vec, action_mask))

    def save_episode(self) -> None:
        """Write the current episode (videos, parquet, metadata) and count it in the per-embodiment statistics."""
        if not self._episode_rows:
            raise EgoXDataError("save_episode() with no frames", episode=self._episode_index)
        with keep_scheduling_policy():  # the AV1 encoder would leave this process real-time (see scheduling.py)
            self.dataset.save_episode()
        embodiment = self._episode_embodiment
        assert embodiment is not None
        stats = self._stats.setdefault(
            embodiment,
            {layout.STATE_KEY: RunningStats(layout.STATE.size), layout.ACTION_KEY: RunningStats(layout.ACTION.size)},
        )
        for state_vec, state_mask, action_vec, action_mask in self._episode_rows:
            stats[layout.STATE_KEY].update(state_vec, state_mask)
            stats[layout.ACTION_KEY].update(action_vec, action_mask)
        counts = self._episodes.setdefault(embodiment, {"episodes": 0, "frames": 0})
        counts["episodes"] += 1
        counts["frames"] += len(self._episode_rows)
        self._episode_index += 1
        self._reset_episode()

    def discard_episode(self) -> None:
        """Drop the frames added since the last :meth:`save_episode`."""
        if self._episode_rows:
            self.dataset.clear_episode_buffer()
        self._reset_episode()

    def egox_meta(self) -> dict:
        """The ``meta/egox.json`` content for what has been written so far."""
        return build_egox_meta(self.image_size, self._episodes, [{"source": self.source, "settings": self.settings}])

    def finalize(self) -> Path:
        """Finish the dataset, add per-embodiment statistics and ``meta/egox.json``, and move it onto ``root``."""
        from lerobot.datasets.io_utils import load_stats, write_stats

        if self._episode_rows:
            raise EgoXDataError(
                "unsaved frames at finalize: call save_episode() or discard_episode()", episode=self._episode_index
            )
        if not self._episodes:
            raise EgoXDataError("no episodes were saved; refusing to write an empty dataset", file=str(self.root))
        self.dataset.finalize()
        images = self._staging / "images"
        if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
            shutil.rmtree(images)  # LeRobot's temporary frame folder, empty once videos are encoded
        stats = load_stats(self._staging) or {}
        for embodiment, by_key in self._stats.items():
            for key, running in by_key.items():
                value_stats, mask_stats = running.to_stats()
                stats[layout.embodiment_stats_key(key, embodiment)] = value_stats
                stats[layout.embodiment_stats_key(layout.MASK_KEYS[key], embodiment)] = mask_stats
        write_stats(stats, self._staging)
        (self._staging / layout.EGOX_META_FILE).write_text(json.dumps(self.egox_meta(), indent=2))
        publish(self._staging, self.root, self.overwrite)
        self._closed = True
        return self.root

    def abort(self) -> None:
        """Discard everything written; nothing is left under ``root``."""
        if not self._closed:
            self._closed = True
            shutil.rmtree(self._staging, ignore_errors=True)

    def __enter__(self) -> EgoXDatasetWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is not None:
            self.abort()
            return
        try:
            self.finalize()
        except BaseException:
            self.abort()
            raise


def publish(staging: Path, root: Path, overwrite: bool) -> None:
    """Move a complete dataset directory onto ``root`` with a rename (replacing an old one if ``overwrite``)."""
    old = None
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} appeared while writing; the new dataset is left at {staging}")
        old = root.parent / f".{root.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(root, old)
    os.rename(staging, root)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
