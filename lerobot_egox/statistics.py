"""Per-embodiment statistics over valid dimensions only, stored so that LeRobot's dataset merging keeps them exact.

For each embodiment ``e`` the writer adds three top-level entries to ``meta/stats.json``:

- ``observation.state@e`` and ``action@e``: ``mean``/``std`` over all frames of ``e`` of the stored values, whose
  masked entries are 0, and ``min``/``max`` over valid entries only; ``count`` is the number of frames of ``e``.
- ``observation.state_mask@e`` and ``observation.action_mask@e``: the same for the masks, so their ``mean`` is the
  per-dimension fraction of valid frames.

LeRobot's aggregation (count-weighted means and the parallel variance formula) merges these exactly, and the
valid-only statistics follow from them: ``mean_valid = mean / f`` and ``E_valid[x^2] = (std^2 + mean^2) / f`` with
``f`` the valid fraction. :func:`valid_stats` does that; use it, not the raw entries.

LeRobot's ``delete_episodes`` and ``split`` keep only the statistics of features and drop these entries;
:func:`embodiment_stats` recomputes them from the data columns, which every stock tool keeps.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from lerobot_egox import layout
from lerobot_egox.embodiments import EMBODIMENTS, embodiment_by_id

# The smallest spread normalisation divides by, in the stored units: 1 cm, 0.01 rad, 0.01 of a rotation-matrix
# entry. Dimensions that barely move (a fixed camera's body pose, the keypoints of a rigid tool) then stay near 0
# instead of turning simulation noise into inputs of many standard deviations.
MIN_STD = 1e-2


def known_embodiment_ids() -> frozenset[int]:
    """Ids of the registered embodiments, read at call time (``embodiments.add_embodiment`` can add more)."""
    return frozenset(spec.id for spec in EMBODIMENTS.values())


# How to restore per-embodiment statistics (and ``meta/egox.json``) that a stock LeRobot tool dropped.
REPAIR_COMMAND = "egox-validate --root {root} --repair"


class RunningStats:
    """Accumulates the stored-form statistics of one feature for one embodiment, frame by frame."""

    def __init__(self, size: int) -> None:
        self.count = 0
        self.total = np.zeros(size)
        self.total_sq = np.zeros(size)
        self.valid = np.zeros(size)
        self.min = np.full(size, np.inf)
        self.max = np.full(size, -np.inf)

    def update(self, values: np.ndarray, mask: np.ndarray) -> None:
        """Add one frame (``(D,)``) or several (``(N, D)``): ``values`` with masked entries already 0, ``mask`` 0/1."""
        values = np.atleast_2d(np.asarray(values, dtype=np.float64))
        mask = np.atleast_2d(mask)
        valid = mask > 0
        self.count += len(values)
        self.total += values.sum(axis=0)
        self.total_sq += (values**2).sum(axis=0)
        self.valid += mask.sum(axis=0)
        self.min = np.minimum(self.min, np.where(valid, values, np.inf).min(axis=0))
        self.max = np.maximum(self.max, np.where(valid, values, -np.inf).max(axis=0))

    def to_stats(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """``(value_stats, mask_stats)`` in the stored form described in the module docstring."""
        n = max(self.count, 1)
        mean = self.total / n
        std = np.sqrt(np.maximum(self.total_sq / n - mean**2, 0.0))
        never = self.valid == 0
        value_stats = {
            "mean": mean,
            "std": std,
            "min": np.where(never, 0.0, self.min),
            "max": np.where(never, 0.0, self.max),
            "count": np.array([self.count]),
        }
        frac = self.valid / n
        mask_stats = {
            "mean": frac,
            "std": np.sqrt(frac * (1 - frac)),
            "min": np.where(self.valid == self.count, 1.0, 0.0),
            "max": np.where(never, 0.0, 1.0),
            "count": np.array([self.count]),
        }
        return value_stats, mask_stats


def vector_column(table: pa.Table, key: str, size: int) -> np.ndarray:
    """A fixed-size list column of a data table as an ``(rows, size)`` array."""
    column = table.column(key).combine_chunks()
    return column.flatten().to_numpy(zero_copy_only=False).reshape(-1, size)


def embodiment_stats(tables: Iterable[pa.Table]) -> dict[str, dict[str, np.ndarray]]:
    """The per-embodiment entries of ``meta/stats.json`` (see the module docstring) computed from data tables with
    the EgoX columns; rows of an unknown embodiment id are left out."""
    running: dict[tuple[str, str], RunningStats] = {}
    known_ids = known_embodiment_ids()
    for table in tables:
        ids = table.column(layout.EMBODIMENT_ID_KEY).to_numpy().reshape(-1)
        for vector in layout.VECTORS.values():
            values = vector_column(table, vector.key, vector.size)
            mask = vector_column(table, layout.MASK_KEYS[vector.key], vector.size)
            for emb_id in np.unique(ids):
                if int(emb_id) not in known_ids:
                    continue
                rows = ids == emb_id
                key = (vector.key, embodiment_by_id(int(emb_id)).name)
                running.setdefault(key, RunningStats(vector.size)).update(values[rows], mask[rows])
    entries: dict[str, dict[str, np.ndarray]] = {}
    for (feature_key, embodiment), stats in sorted(running.items()):
        value_stats, mask_stats = stats.to_stats()
        entries[layout.embodiment_stats_key(feature_key, embodiment)] = value_stats
        entries[layout.embodiment_stats_key(layout.MASK_KEYS[feature_key], embodiment)] = mask_stats
    return entries


def embodiments_in_stats(stats: dict) -> list[str]:
    """Names of the embodiments that have per-embodiment statistics in a stats dict."""
    prefix = f"{layout.STATE_KEY}@"
    return sorted(key[len(prefix) :] for key in stats if key.startswith(prefix))


def frame_count(stats: dict, embodiment: str) -> int:
    """Number of frames of one embodiment in the dataset the statistics describe."""
    value = stats[layout.embodiment_stats_key(layout.STATE_KEY, embodiment)]["count"]
    return int(np.asarray(value).reshape(-1)[0])


def valid_stats(stats: dict, feature_key: str, embodiment: str, min_std: float = MIN_STD) -> dict[str, np.ndarray]:
    """Valid-only ``mean``, ``std`` (at least ``min_std``), ``min``, ``max`` and per-dimension ``valid_count``
    of ``observation.state`` or ``action`` for one embodiment. Dimensions never valid get mean 0 and std 1."""
    value_key = layout.embodiment_stats_key(feature_key, embodiment)
    mask_key = layout.embodiment_stats_key(layout.MASK_KEYS[feature_key], embodiment)
    if value_key not in stats or mask_key not in stats:
        known = embodiments_in_stats(stats)
        raise KeyError(
            f"no per-embodiment statistics {value_key!r} / {mask_key!r}; the dataset has them for {known}. "
            "LeRobot's delete_episodes and split drop them: restore them with "
            f"`{REPAIR_COMMAND.format(root='DATASET_ROOT')}`"
        )
    values, masks = stats[value_key], stats[mask_key]
    mean, std = np.asarray(values["mean"], np.float64), np.asarray(values["std"], np.float64)
    frac = np.asarray(masks["mean"], np.float64)
    count = float(np.asarray(values["count"]).reshape(-1)[0])
    safe = np.where(frac > 0, frac, 1.0)
    valid_mean = mean / safe
    valid_var = np.maximum((std**2 + mean**2) / safe - valid_mean**2, 0.0)
    never = frac <= 0
    return {
        "mean": np.where(never, 0.0, valid_mean).astype(np.float32),
        "std": np.where(never, 1.0, np.maximum(np.sqrt(valid_var), min_std)).astype(np.float32),
        "min": np.asarray(values["min"], np.float32),
        "max": np.asarray(values["max"], np.float32),
        "valid_count": np.rint(frac * count).astype(np.int64),
    }
