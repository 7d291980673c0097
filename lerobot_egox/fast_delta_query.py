"""Faster delta-timestamp queries for LeRobot 0.6.x datasets: each column is read on its own.

With ``delta_timestamps`` (ACT's action chunk, MXT+'s future observations) LeRobot 0.6.1's
``DatasetReader._query_hf_dataset`` runs ``hf_dataset[key][indices]`` once per delta key. Because the
``datasets`` table carries a custom transform (``hf_transform_to_torch``), that expression builds a ``Column``
(three deep copies of every feature, per-dimension names included) and then fetches, decodes and converts
*every* column of the queried rows, to keep one. ``_get_query_timestamps`` does the same to read ``timestamp``.
On an EgoX dataset (105 + 57 named state/action dimensions and their masks) these queries cost more than
decoding the video frames.

``ColumnViewDatasetReader`` answers the same queries from cached single-column views
(``hf_dataset.select_columns(key)``, a zero-copy projection that keeps the transform), so each query fetches and
converts only its own column. The transform is column-wise, so items are identical (keys, dtypes, values,
``*_is_pad``); when the table carries any other format or transform the reader defers to LeRobot's own query.
A numeric column (numbers or fixed-size lists of them, the state, action, mask, id and timestamp columns) is
converted straight from arrow's buffers into the tensor the transform's ``torch.tensor`` calls would stack (floats
in torch's default dtype, integers as int64), instead of row by row through Python lists: an action chunk of 30
to 100 rows was that many ``torch.tensor`` calls. Other columns take the transform's path.

``install()`` (called when ``lerobot_egox`` is imported) makes ``LeRobotDataset`` build this reader, only for the
lerobot versions it was verified on (``lerobot_versions.VERIFIED_LEROBOT_VERSIONS``); otherwise it does nothing. Set
``LEROBOT_EGOX_STOCK_DATASET_READER=1`` to keep LeRobot's reader. A DataLoader worker started with ``spawn``
(lerobot-train's default) unpickles the reader by its class, which imports this package there too.

The upstream fix is the same change inside ``lerobot/datasets/dataset_reader.py``: a cached
``_column_view(key)`` (``hf_dataset.select_columns(key)``, rebuilt when ``hf_dataset`` or its format changes),
used by ``_query_hf_dataset`` as ``torch.stack(self._column_view(key)[relative_indices][key])`` and by
``_get_query_timestamps`` for ``timestamp``, with numeric columns converted from arrow in one call. LeRobot's main
branch has since done the first part (single-column views, plus batched ``get_items``); once a release with both is
the minimum, drop this module.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import datasets
import pyarrow as pa
import torch
from lerobot.datasets import lerobot_dataset
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.io_utils import hf_transform_to_torch

from lerobot_egox.lerobot_versions import lerobot_version_is_verified

logger = logging.getLogger(__name__)

STOCK_READER_ENV = "LEROBOT_EGOX_STOCK_DATASET_READER"
"""Environment variable; ``1`` keeps LeRobot's own reader."""

_TIMESTAMP_KEY = "timestamp"


def _transform_dtype(value_type: pa.DataType) -> torch.dtype | None:
    """The dtype ``torch.tensor`` gives a Python value read from an arrow ``value_type`` (what
    ``hf_transform_to_torch`` makes of it); ``None`` where the numeric path does not apply."""
    if pa.types.is_floating(value_type):
        return torch.get_default_dtype()
    if pa.types.is_integer(value_type) and not pa.types.is_uint64(value_type):
        return torch.int64
    if pa.types.is_boolean(value_type):
        return torch.bool
    return None


def _numeric_value_type(column_type: pa.DataType) -> pa.DataType | None:
    """The value type of a column of numbers or of fixed-size lists of them, ``None`` for any other column."""
    if pa.types.is_fixed_size_list(column_type):
        column_type = column_type.value_type
    return column_type if _transform_dtype(column_type) is not None else None


def numeric_rows(table: pa.Table, key: str) -> torch.Tensor | None:
    """Column ``key`` of ``table`` as one tensor, row by row what ``hf_transform_to_torch`` makes of each row
    (``torch.tensor`` of its Python value: floats in torch's default dtype, integers as int64), stacked; read from
    arrow's buffers instead of through Python lists. ``None`` for any column but null-free numbers or fixed-size
    lists of them (strings, nested or variable-length lists), which keep the transform's path."""
    value_type = _numeric_value_type(table.schema.field(key).type)
    if value_type is None:
        return None
    column = table.column(key).combine_chunks()
    width = column.type.list_size if pa.types.is_fixed_size_list(column.type) else None
    values = column if width is None else column.flatten()
    if column.null_count or values.null_count:
        return None
    dtype = _transform_dtype(value_type)
    array = values.to_numpy(zero_copy_only=False)
    if width is not None:
        array = array.reshape(len(column), width)
    return torch.tensor(array, dtype=dtype)


class ColumnViewDatasetReader(DatasetReader):
    """LeRobot's ``DatasetReader`` whose delta-timestamp queries read one column at a time."""

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_column_views", None)  # rebuilt on first use in the receiving process
        return state

    def _column_views_valid(self) -> bool:
        """Whether single-column views can stand in for row queries: LeRobot's own column-wise transform."""
        fmt = self.hf_dataset.format
        return fmt["type"] == "custom" and fmt["format_kwargs"].get("transform") is hf_transform_to_torch

    def _column_view(self, key: str, arrow: bool = False) -> datasets.Dataset | None:
        """A cached ``select_columns(key)`` view of ``hf_dataset``, rebuilt when the table or its format changes;
        with ``arrow``, formatted as arrow tables, and only for a numeric column (else ``None``)."""
        source, fmt = self.hf_dataset, self.hf_dataset.format
        cached = self.__dict__.get("_column_views")
        if cached is None or cached[0] is not source or cached[1] != fmt:
            cached = (source, fmt, {})
            self._column_views = cached
        views = cached[2]
        if (key, arrow) not in views:
            if not arrow:
                views[key, arrow] = source.select_columns(key)
            elif _numeric_value_type(source.data.schema.field(key).type) is None:
                views[key, arrow] = None
            else:
                views[key, arrow] = source.select_columns(key).with_format("arrow")
        return views[key, arrow]

    def _relative(self, indices: list[int]) -> list[int]:
        if self._absolute_to_relative_idx is None:
            return indices
        return [self._absolute_to_relative_idx[idx] for idx in indices]

    def _query_column(self, key: str, indices: list[int]) -> torch.Tensor:
        """Rows ``indices`` (absolute) of column ``key``, stacked as LeRobot's query stacks them."""
        relative, arrow_view = self._relative(indices), self._column_view(key, arrow=True)
        rows = None if arrow_view is None else numeric_rows(arrow_view[relative], key)
        return torch.stack(self._column_view(key)[relative][key]) if rows is None else rows

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        if not self._column_views_valid():
            return super()._query_hf_dataset(query_indices)
        return {
            key: self._query_column(key, q_idx)
            for key, q_idx in query_indices.items()
            if key not in self._meta.video_keys
        }

    def _get_query_timestamps(
        self, current_ts: float, query_indices: dict[str, list[int]] | None = None
    ) -> dict[str, list[float]]:
        if not self._column_views_valid():
            return super()._get_query_timestamps(current_ts, query_indices)
        query_timestamps = {}
        for key in self._meta.video_keys:
            if query_indices is not None and key in query_indices:
                query_timestamps[key] = self._query_column(_TIMESTAMP_KEY, query_indices[key]).tolist()
            else:
                query_timestamps[key] = [current_ts]
        return query_timestamps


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
