"""Checking a dataset on disk against the EgoX contract, reporting every violation with episode, frame and field."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from lerobot_egox import geometry, layout
from lerobot_egox.embodiments import EMBODIMENTS, embodiment_by_id

ROTATION_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Violation:
    """One breach of the contract. ``episode``/``frame`` are None for dataset-level problems."""

    field: str
    message: str
    episode: int | None = None
    frame: int | None = None
    file: str | None = None

    def __str__(self) -> str:
        where = [f"{k} {v}" for k, v in (("episode", self.episode), ("frame", self.frame)) if v is not None]
        location = f"{self.file}: " if self.file else ""
        return f"{location}{' '.join(where) + ' ' if where else ''}field {self.field}: {self.message}"


def _check_info(root: Path, info: dict) -> Iterator[Violation]:
    file = "meta/info.json"
    if info.get("robot_type") != layout.ROBOT_TYPE:
        yield Violation("robot_type", f"is {info.get('robot_type')!r}, expected {layout.ROBOT_TYPE!r}", file=file)
    if info.get("fps") != layout.FPS:
        yield Violation("fps", f"is {info.get('fps')}, expected {layout.FPS}", file=file)
    features = info.get("features", {})
    image_shape = tuple(features.get(layout.IMAGE_KEY, {}).get("shape", ()))
    image_size = image_shape[:2] if len(image_shape) == 3 else layout.DEFAULT_IMAGE_SIZE
    expected = layout.features(image_size)
    for key, spec in expected.items():
        if key not in features:
            yield Violation(key, "feature missing", file=file)
            continue
        actual = features[key]
        dtypes = ("video", "image") if key == layout.IMAGE_KEY else (spec["dtype"],)
        if actual.get("dtype") not in dtypes:
            yield Violation(key, f"dtype {actual.get('dtype')!r}, expected {' or '.join(dtypes)}", file=file)
        if tuple(actual.get("shape", ())) != tuple(spec["shape"]):
            yield Violation(key, f"shape {actual.get('shape')}, expected {list(spec['shape'])}", file=file)
        if list(actual.get("names") or []) != list(spec["names"]):
            yield Violation(key, "dimension names differ from the EgoX layout", file=file)
    if len(image_shape) == 3 and image_shape[2] != 3:
        yield Violation(layout.IMAGE_KEY, f"shape {list(image_shape)} is not RGB (H, W, 3)", file=file)
    video_info = features.get(layout.IMAGE_KEY, {}).get("info") or {}
    for axis, size in (("height", image_size[0]), ("width", image_size[1])):
        stored = video_info.get(f"video.{axis}")
        if stored is not None and stored != size:
            yield Violation(layout.IMAGE_KEY, f"video {axis} {stored} differs from feature shape {size}", file=file)
    extra = sorted(set(features) - set(expected) - {"timestamp", "frame_index", "episode_index", "index", "task_index"})
    if extra:
        yield Violation("features", f"features outside the EgoX layout {extra} (they prevent merging)", file=file)
    if not (root / layout.EGOX_META_FILE).exists():
        yield Violation(
            layout.EGOX_META_FILE,
            "missing (lerobot-edit-dataset merge drops it: merge EgoX datasets with egox-merge)",
            file=layout.EGOX_META_FILE,
        )
        return
    meta = json.loads((root / layout.EGOX_META_FILE).read_text())
    file = layout.EGOX_META_FILE
    if meta.get("egox_schema") != layout.SCHEMA_VERSION:
        yield Violation("egox_schema", f"is {meta.get('egox_schema')}, expected {layout.SCHEMA_VERSION}", file=file)
    if tuple(meta.get("image_size", ())) != tuple(image_size):
        yield Violation(
            "image_size", f"{meta.get('image_size')} differs from the image feature {image_size}", file=file
        )
    if meta.get("fps") != layout.FPS:
        yield Violation("fps", f"is {meta.get('fps')}, expected {layout.FPS}", file=file)
    if meta.get("layout") != layout.layout_description():
        yield Violation("layout", "slot layout differs from this version of EgoX", file=file)
    unknown = sorted(set(meta.get("embodiments", {})) - set(EMBODIMENTS))
    if unknown:
        yield Violation("embodiments", f"unknown embodiments {unknown}", file=file)


def _columns(table, key: str, size: int) -> np.ndarray:
    column = table.column(key).combine_chunks()
    return column.flatten().to_numpy(zero_copy_only=False).reshape(-1, size)


def _check_vector(
    name: str,
    vector: layout.Vector,
    values: np.ndarray,
    mask: np.ndarray,
    structural: np.ndarray,
    episodes: np.ndarray,
    frames: np.ndarray,
    file: str,
) -> Iterator[Violation]:
    """Row-wise checks of one vector and its mask; ``structural`` is each row's embodiment mask."""
    mask_key = layout.MASK_KEYS[vector.key]
    checks = [
        (~np.isin(mask, (0.0, 1.0)), mask_key, "mask is not 0/1"),
        (~np.isfinite(values), name, "non-finite value"),
        ((mask == 0) & (values != 0) & np.isfinite(values), name, "masked value is not 0"),
        ((mask == 1) & (structural == 0), mask_key, "valid where the embodiment has no such dimension"),
    ]
    for bad, field, message in checks:
        for row, dim in zip(*np.nonzero(bad), strict=True):
            yield Violation(
                f"{field}[{vector.names[dim]}]",
                f"{message} ({values[row, dim] if field == name else mask[row, dim]})",
                int(episodes[row]),
                int(frames[row]),
                file,
            )
    for slot in vector.slots:
        if slot.kind != "pose":
            continue
        rot = vector.offsets[slot.name].start + 3
        checked = (mask[:, rot : rot + 6] == 1).all(axis=1) & np.isfinite(values[:, rot : rot + 6]).all(axis=1)
        error = np.zeros(len(values))
        error[checked] = geometry.rot6d_error(values[checked, rot : rot + 6].astype(np.float64))
        for row in np.flatnonzero(error > ROTATION_TOLERANCE):
            yield Violation(
                f"{name}.{slot.name}",
                f"6D rotation not orthonormal (error {error[row]:.3g})",
                int(episodes[row]),
                int(frames[row]),
                file,
            )


def _check_data(root: Path, stats: dict) -> Iterator[Violation]:
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        yield Violation("data", "no parquet files under data/", file="data")
        return
    seen_ids: set[int] = set()
    episode_embodiment: dict[int, int] = {}
    for path in files:
        file = str(path.relative_to(root))
        table = pq.read_table(path)
        missing = [
            k
            for k in (*layout.VECTORS, *layout.MASK_KEYS.values(), layout.EMBODIMENT_ID_KEY)
            if k not in table.column_names
        ]
        if missing:
            yield Violation(",".join(missing), "columns missing", file=file)
            continue
        episodes = table.column("episode_index").to_numpy()
        frames = table.column("frame_index").to_numpy()
        ids = table.column(layout.EMBODIMENT_ID_KEY).to_numpy().reshape(-1)
        known_ids = {spec.id for spec in EMBODIMENTS.values()}
        for row in np.flatnonzero(~np.isin(ids, list(known_ids))):
            yield Violation(
                layout.EMBODIMENT_ID_KEY,
                f"unknown embodiment id {ids[row]}",
                int(episodes[row]),
                int(frames[row]),
                file,
            )
        ids = np.where(np.isin(ids, list(known_ids)), ids, -1)
        for episode, emb in zip(episodes, ids, strict=True):
            first = episode_embodiment.setdefault(int(episode), int(emb))
            if first != emb:
                yield Violation(
                    layout.EMBODIMENT_ID_KEY, f"changes within the episode ({first} -> {emb})", int(episode), None, file
                )
                episode_embodiment[int(episode)] = int(emb)
        seen_ids.update(int(i) for i in ids if i >= 0)
        for vector in layout.VECTORS.values():
            values = _columns(table, vector.key, vector.size)
            mask = _columns(table, layout.MASK_KEYS[vector.key], vector.size)
            structural = np.ones_like(mask)
            for emb_id in np.unique(ids[ids >= 0]):
                structural[ids == emb_id] = embodiment_by_id(emb_id).structural_mask(vector.key)
            yield from _check_vector(vector.key, vector, values, mask, structural, episodes, frames, file)
    for emb_id in sorted(seen_ids):
        name = embodiment_by_id(emb_id).name
        for key in (*layout.VECTORS, *layout.MASK_KEYS.values()):
            if layout.embodiment_stats_key(key, name) not in stats:
                yield Violation(
                    layout.embodiment_stats_key(key, name),
                    f"per-embodiment statistics missing for {name}",
                    file="meta/stats.json",
                )


def validate_dataset(root: str | Path) -> list[Violation]:
    """Every violation of the EgoX contract found in the dataset at ``root`` (empty when it conforms)."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        return [Violation("meta/info.json", "missing: not a LeRobotDataset v3.0 root", file=str(root))]
    info = json.loads(info_path.read_text())
    violations = list(_check_info(root, info))
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    if not stats:
        violations.append(Violation("meta/stats.json", "missing or empty", file="meta/stats.json"))
    violations.extend(_check_data(root, stats))
    return violations
