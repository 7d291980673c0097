"""Faster delta-timestamp queries for LeRobot 0.6.x datasets: each column is read on its own.

With ``delta_timestamps`` (ACT's action chunk, MXT+'s future observations) LeRobot 0.6.1's
``DatasetReader._query_hf_dataset`` runs ``hf_dataset[key][indices]`` once per delta key. Because the
``datasets`` table carries a custom transform (``hf_transform_to_torch``), that expression builds a ``Column``
(three deep copies of every feature, per-dimension names included) and then fetches, decodes and converts
*every* column of the queried rows, to keep one. ``_get_query_timestamps`` does the same to read ``timestamp``.
On an EgoX dataset (105 + 57 named state/action dimensions and their masks) these queries cost more than
decoding the video frames.

``ColumnViewDatasetReader`` answers the same queries one column at a time. A numeric column (numbers or fixed-size
lists of them: the state, action, mask, id and timestamp columns) is read by row position straight from the table's
buffers (numpy views of its chunks, kept per column), into the tensor the transform's ``torch.tensor`` calls would
stack (floats in torch's default dtype, integers as int64): an action chunk of 30 to 100 rows was that many
``torch.tensor`` calls. Other columns, and tables whose rows go through an indices mapping (``select``,
``shuffle``), are read from a cached single-column view (``hf_dataset.select_columns(key)``, a zero-copy projection
that keeps the transform). The transform is column-wise, so items are identical (keys, dtypes, values, ``*_is_pad``);
when the table carries any other format or transform the reader defers to LeRobot's own query.

LeRobot 0.6.1 also reads an episode's metadata row (``meta.episodes[ep_idx]``, which ``datasets`` formats whole)
three times per item: for the episode's bounds, the video's start time and the video's path. The reader keeps
LeRobot's own reads of each episode (:class:`EpisodeRead`) until ``meta.episodes`` is replaced. Datasets with depth
videos or several cameras keep LeRobot's video query, which decodes cameras on a thread pool. The two methods
that take these reads copy LeRobot 0.6.1's code; where the installed LeRobot's differ from it
(``COPIED_LEROBOT_METHODS``, their source's SHA-256), LeRobot's own run.

``install()`` (called when ``lerobot_egox`` is imported) makes ``LeRobotDataset`` build this reader, only for the
lerobot versions it was verified on (``lerobot_versions.VERIFIED_LEROBOT_VERSIONS``); otherwise it does nothing. Set
``LEROBOT_EGOX_STOCK_DATASET_READER=1`` to keep LeRobot's reader. A DataLoader worker started with ``spawn``
(lerobot-train's default) unpickles the reader by its class, which imports this package there too.

The upstream fix is the same change inside ``lerobot/datasets/dataset_reader.py``: numeric columns read from the
table's buffers (a single-column view elsewhere), cached until ``hf_dataset`` or its format changes, for
``_query_hf_dataset`` and for ``timestamp`` in ``_get_query_timestamps``; and the per-episode fields that
``_get_query_indices`` and ``_query_videos`` use read once per episode, column-wise, when the metadata is loaded.
LeRobot's main branch has since done part of the first (single-column views, plus batched ``get_items``); once a
release with all of it is the minimum, drop this module.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import logging
import os
from pathlib import Path
from typing import Any

import datasets
import numpy as np
import pyarrow as pa
import torch
from lerobot.datasets import dataset_reader, lerobot_dataset
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.io_utils import hf_transform_to_torch

from lerobot_egox.lerobot_versions import lerobot_version_is_verified

logger = logging.getLogger(__name__)

STOCK_READER_ENV = "LEROBOT_EGOX_STOCK_DATASET_READER"
"""Environment variable; ``1`` keeps LeRobot's own reader."""

_TIMESTAMP_KEY = "timestamp"


def _transform_dtype(value_type: pa.DataType) -> torch.dtype | None:
    """The dtype ``torch.tensor`` gives a Python value read from an arrow ``value_type`` (what
    ``hf_transform_to_torch`` makes of it) now: floats take torch's default dtype at the time of the call; ``None``
    where the numeric path does not apply."""
    if pa.types.is_floating(value_type):
        return torch.get_default_dtype()
    if pa.types.is_integer(value_type) and not pa.types.is_uint64(value_type):
        return torch.int64
    if pa.types.is_boolean(value_type):
        return torch.bool
    return None


def _numeric_value_type(column_type: pa.DataType) -> pa.DataType | None:
    """The value type of a column of numbers or of non-empty fixed-size lists of them, ``None`` for any other column
    (an empty list becomes ``torch.tensor([])``, float whatever its value type)."""
    if pa.types.is_fixed_size_list(column_type):
        if column_type.list_size == 0:
            return None
        column_type = column_type.value_type
    return column_type if _transform_dtype(column_type) is not None else None


def _chunk_values(chunk: pa.Array) -> np.ndarray | None:
    """One chunk of a numeric column as numpy rows (a view of arrow's buffer; booleans, bit-packed in arrow, are
    copied once); ``None`` if it holds a null."""
    width = chunk.type.list_size if pa.types.is_fixed_size_list(chunk.type) else None
    values = chunk if width is None else chunk.flatten()
    if chunk.null_count or values.null_count:
        return None
    array = values.to_numpy(zero_copy_only=not pa.types.is_boolean(values.type))
    return array if width is None else array.reshape(len(chunk), width)


class NumericColumn:
    """A null-free column of numbers, or of fixed-size lists of them, read by row position straight from the
    table's buffers: rows come out as the tensor that ``hf_transform_to_torch`` makes of each row (``torch.tensor``
    of its Python value: floats in torch's default dtype, integers as int64), stacked, without going through
    Python lists or ``datasets``' row formatting."""

    def __init__(self, name: str, chunks: list[np.ndarray], value_type: pa.DataType) -> None:
        self.name = name
        self._chunks = [chunk for chunk in chunks if len(chunk)]
        lengths = np.array([len(chunk) for chunk in self._chunks], dtype=np.int64)
        self._ends = np.cumsum(lengths)
        self._starts = self._ends - lengths
        self._value_type = value_type

    @classmethod
    def of(cls, name: str, column: pa.ChunkedArray) -> NumericColumn | None:
        """Column ``name`` as a ``NumericColumn``; ``None`` for any other column (strings, nested, variable-length
        or empty lists, uint64, nulls), which keeps the transform's path."""
        value_type = _numeric_value_type(column.type)
        if value_type is None:
            return None
        chunks = [_chunk_values(chunk) for chunk in column.chunks]
        if any(chunk is None for chunk in chunks):
            return None
        return cls(name, chunks, value_type)

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def rows(self, positions: list[int]) -> torch.Tensor:
        """The rows at ``positions`` (0-based in the table), stacked, in a tensor of their own."""
        if not positions or min(positions) < 0 or max(positions) >= len(self):
            raise IndexError(f"rows {list(positions)} of column {self.name!r}: the table has {len(self)} rows")
        positions = np.asarray(positions, dtype=np.int64)
        chunk_ids = np.searchsorted(self._ends, positions, side="right")
        first = chunk_ids[0]
        if (chunk_ids == first).all():
            rows = self._chunks[first][positions - self._starts[first]]
        else:
            rows = np.stack([self._chunks[c][p - self._starts[c]] for c, p in zip(chunk_ids, positions, strict=True)])
        return torch.from_numpy(rows).to(_transform_dtype(self._value_type))


COPIED_LEROBOT_METHODS = {
    "_get_query_indices": "e101a2bd44ebc5b1d222c2f2a67ecc718636445e9084f16c0508176e755f5c85",
    "_query_videos": "cbd8ba469df2a2f7d759382c5f8c4bcb837786044d9aebde80ea1b9a72e13a0a",
}
"""SHA-256 of the source of the lerobot 0.6.1 ``DatasetReader`` methods that the reader's overrides copy, with
the episode reads kept."""


def _lerobot_methods_are_as_copied() -> bool:
    """Whether the installed LeRobot's ``DatasetReader`` methods are the code the overrides copy; where any differs
    (a fix in a patch release) the overrides defer to LeRobot's own."""
    try:
        sources = {name: inspect.getsource(getattr(DatasetReader, name)) for name in COPIED_LEROBOT_METHODS}
    except (OSError, TypeError):
        return False
    return all(
        hashlib.sha256(sources[name].encode()).hexdigest() == digest for name, digest in COPIED_LEROBOT_METHODS.items()
    )


EPISODE_READS_KEPT = _lerobot_methods_are_as_copied()
"""Whether the reader keeps each episode's metadata reads (see :func:`_lerobot_methods_are_as_copied`)."""


def _rows_are_table_rows(dataset: datasets.Dataset) -> bool:
    """Whether row ``i`` of ``dataset`` is row ``i`` of its arrow table (no ``select``/``shuffle`` indices
    mapping in between)."""
    return "_indices" in vars(dataset) and dataset._indices is None


class ColumnViewDatasetReader(DatasetReader):
    """LeRobot's ``DatasetReader`` whose delta-timestamp queries read one column at a time, and whose episode
    metadata is read once per episode."""

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for cache in ("_egox_column_cache", "_egox_episode_reads"):
            state.pop(cache, None)  # rebuilt on first use in the receiving process
        return state

    def _columns_for_format(self) -> dict[str, datasets.Dataset | NumericColumn] | None:
        """The cached columns of ``hf_dataset`` by key (filled by :meth:`_column_view`), rebuilt when the table or
        its format changes; ``None`` unless the table carries LeRobot's own column-wise transform, the one that
        single columns can stand in for."""
        source, fmt = self.hf_dataset, self.hf_dataset.format  # ``format`` lists the columns: read it once
        cached = self.__dict__.get("_egox_column_cache")
        if cached is None or cached[0] is not source or cached[1] != fmt:
            lerobots_transform = (
                fmt["type"] == "custom"
                and fmt["format_kwargs"].get("transform") is hf_transform_to_torch
                and set(fmt["columns"]) == set(source.column_names)  # over every column
            )
            cached = (source, fmt, {} if lerobots_transform else None)
            self._egox_column_cache = cached
        return cached[2]

    def _column_view(self, views: dict, key: str) -> datasets.Dataset | NumericColumn:
        """Column ``key`` of ``hf_dataset``: a ``NumericColumn`` where it is numeric and rows are table rows, else a
        ``select_columns(key)`` view (zero-copy, transform kept); kept in ``views``."""
        if key not in views:
            source = self.hf_dataset
            numeric = NumericColumn.of(key, source.data.column(key)) if _rows_are_table_rows(source) else None
            views[key] = numeric if numeric is not None else source.select_columns(key)
        return views[key]

    def _relative(self, indices: list[int]) -> list[int]:
        if self._absolute_to_relative_idx is None:
            return indices
        return [self._absolute_to_relative_idx[idx] for idx in indices]

    def _query_column(self, views: dict, key: str, indices: list[int]) -> torch.Tensor:
        """Rows ``indices`` (absolute) of column ``key``, stacked as LeRobot's query stacks them."""
        relative, view = self._relative(indices), self._column_view(views, key)
        if isinstance(view, NumericColumn):
            return view.rows(relative)
        return torch.stack(view[relative][key])

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        views = self._columns_for_format()
        if views is None:
            return super()._query_hf_dataset(query_indices)
        return {
            key: self._query_column(views, key, q_idx)
            for key, q_idx in query_indices.items()
            if key not in self._meta.video_keys
        }

    def _get_query_timestamps(
        self, current_ts: float, query_indices: dict[str, list[int]] | None = None
    ) -> dict[str, list[float]]:
        views = self._columns_for_format()
        if views is None:
            return super()._get_query_timestamps(current_ts, query_indices)
        query_timestamps = {}
        for key in self._meta.video_keys:
            if query_indices is not None and key in query_indices:
                query_timestamps[key] = self._query_column(views, _TIMESTAMP_KEY, query_indices[key]).tolist()
            else:
                query_timestamps[key] = [current_ts]
        return query_timestamps

    def _episode_read(self, ep_idx: int) -> EpisodeRead:
        """LeRobot's own reads of episode ``ep_idx``'s metadata row and video paths, kept until
        ``meta.episodes`` is replaced: ``datasets`` formats the whole row on every read, three times per item."""
        episodes = self._meta.episodes
        cached = self.__dict__.get("_egox_episode_reads")
        if cached is None or cached[0] is not episodes:
            cached = (episodes, {})
            self._egox_episode_reads = cached
        if ep_idx not in cached[1]:
            row = episodes[ep_idx]
            paths = {key: self._meta.get_video_file_path(ep_idx, key) for key in self._meta.video_keys}
            cached[1][ep_idx] = EpisodeRead(row, paths)
        return cached[1][ep_idx]

    def _get_query_indices(self, abs_idx: int, ep_idx: int) -> tuple[dict[str, list[int]], dict[str, torch.Tensor]]:
        # LeRobot 0.6.1's computation, with the episode's bounds read once
        if not EPISODE_READS_KEPT:
            return super()._get_query_indices(abs_idx, ep_idx)
        row = self._episode_read(ep_idx).row
        ep_start, ep_end = row["dataset_from_index"], row["dataset_to_index"]
        query_indices = {
            key: [max(ep_start, min(ep_end - 1, abs_idx + delta)) for delta in delta_idx]
            for key, delta_idx in self.delta_indices.items()
        }
        padding = {
            f"{key}_is_pad": torch.BoolTensor(
                [(abs_idx + delta < ep_start) | (abs_idx + delta >= ep_end) for delta in delta_idx]
            )
            for key, delta_idx in self.delta_indices.items()
        }
        return query_indices, padding

    def _query_videos(self, query_timestamps: dict[str, list[float]], ep_idx: int) -> dict[str, torch.Tensor]:
        # LeRobot 0.6.1's decoding, with the episode's start times and video paths read once; depth videos and
        # several cameras (decoded on a thread pool there) keep LeRobot's own path
        if not EPISODE_READS_KEPT or self._meta.depth_keys or len(query_timestamps) > 1:
            return super()._query_videos(query_timestamps, ep_idx)
        episode = self._episode_read(ep_idx)
        frames = {}
        for vid_key, query_ts in query_timestamps.items():
            from_timestamp = episode.row[f"videos/{vid_key}/from_timestamp"]
            frames[vid_key] = dataset_reader.decode_video_frames(  # as installed at call time
                self.root / episode.video_paths[vid_key],
                [from_timestamp + ts for ts in query_ts],
                self._tolerance_s,
                self._video_backend,
                return_uint8=self._return_uint8,
                is_depth=False,
            ).squeeze(0)
        return frames


@dataclasses.dataclass(frozen=True)
class EpisodeRead:
    """One episode's metadata row (``meta.episodes[ep_idx]``) and its video files, relative to the root."""

    row: dict[str, Any]
    video_paths: dict[str, Path]


def is_installed() -> bool:
    """Whether ``LeRobotDataset`` builds ``ColumnViewDatasetReader``."""
    return lerobot_dataset.DatasetReader is ColumnViewDatasetReader


def install() -> bool:
    """Make ``LeRobotDataset`` build ``ColumnViewDatasetReader`` on verified lerobot versions; return whether it
    does. Datasets built before keep their reader."""
    if os.environ.get(STOCK_READER_ENV) == "1":
        logger.info("%s=1: LeRobot's own dataset reader is kept", STOCK_READER_ENV)
        return False
    if not lerobot_version_is_verified("dataset reader"):
        return False
    if lerobot_dataset.DatasetReader not in (DatasetReader, ColumnViewDatasetReader):
        logger.info("LeRobotDataset already builds %s: it is kept", lerobot_dataset.DatasetReader.__qualname__)
        return False
    lerobot_dataset.DatasetReader = ColumnViewDatasetReader
    return True


def uninstall() -> None:
    """Make ``LeRobotDataset`` build LeRobot's own ``DatasetReader`` again."""
    lerobot_dataset.DatasetReader = DatasetReader
