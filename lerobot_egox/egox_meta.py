"""``meta/egox.json``: what it holds, and the same facts derived from the data where a stock LeRobot tool dropped it.

Everything in the file except ``sources`` follows from ``meta/info.json`` (the image size), this version of the
layout and the registry, and the data columns (the embodiment of each episode), which every stock
``lerobot-edit-dataset`` operation keeps. Where the file is missing the sources are recorded as
:data:`UNRECORDED_SOURCE`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lerobot_egox import layout
from lerobot_egox.embodiments import embodiment_by_id, get_embodiment
from lerobot_egox.statistics import known_embodiment_ids

INFO_FILE = "meta/info.json"
DATA_FILES = "data/*/*.parquet"
# The data columns the derived facts and the per-embodiment statistics are computed from.
EGOX_COLUMNS = ("episode_index", *layout.VECTORS, *layout.MASK_KEYS.values(), layout.EMBODIMENT_ID_KEY)
UNRECORDED_SOURCE = {"source": "unrecorded (meta/egox.json was missing; derived from the data)", "settings": {}}

EpisodeCounts = dict[str, dict[str, int]]  # embodiment name -> {"episodes": n, "frames": n}


def build_egox_meta(image_size: tuple[int, int], episodes: EpisodeCounts, sources: list[dict]) -> dict:
    """The ``meta/egox.json`` content of a dataset with these image size, per-embodiment counts and sources."""
    return {
        "egox_schema": layout.SCHEMA_VERSION,
        "robot_type": layout.ROBOT_TYPE,
        "fps": layout.FPS,
        "image_size": [int(image_size[0]), int(image_size[1])],
        "frame_convention": layout.FRAME_CONVENTION,
        "layout": layout.layout_description(),
        "embodiments": {name: get_embodiment(name).describe() for name in sorted(episodes)},
        "episodes": {name: episodes[name] for name in sorted(episodes)},
        "sources": sources,
    }


def read_data_tables(root: str | Path, columns: Iterable[str] = EGOX_COLUMNS) -> list[pa.Table]:
    """``columns`` of every data file of the dataset at ``root``, in the order LeRobot concatenates them."""
    return [pq.read_table(path, columns=list(columns)) for path in sorted(Path(root).glob(DATA_FILES))]


def embodiment_counts(tables: Iterable[pa.Table]) -> EpisodeCounts:
    """Episodes and frames per embodiment in data tables (rows of an unknown embodiment id are left out)."""
    counts: EpisodeCounts = {}
    episodes: dict[str, set[int]] = {}
    for table in tables:
        ids = table.column(layout.EMBODIMENT_ID_KEY).to_numpy().reshape(-1)
        episode_index = table.column("episode_index").to_numpy()
        for emb_id in np.unique(ids):
            if int(emb_id) not in known_embodiment_ids():
                continue
            name = embodiment_by_id(int(emb_id)).name
            rows = ids == emb_id
            counts.setdefault(name, {"episodes": 0, "frames": 0})["frames"] += int(rows.sum())
            episodes.setdefault(name, set()).update(int(e) for e in np.unique(episode_index[rows]))
    for name, members in episodes.items():
        counts[name]["episodes"] = len(members)
    return counts


def image_size(info: dict) -> tuple[int, int]:
    """The (height, width) of the image feature in a ``meta/info.json``, or the default size when it has none."""
    shape = tuple(info.get("features", {}).get(layout.IMAGE_KEY, {}).get("shape", ()))
    return (int(shape[0]), int(shape[1])) if len(shape) == 3 else layout.DEFAULT_IMAGE_SIZE


def recorded_sources(root: str | Path) -> list[dict]:
    """The sources listed in ``root``'s ``meta/egox.json``, or ``[UNRECORDED_SOURCE]`` where it has none."""
    path = Path(root) / layout.EGOX_META_FILE
    try:
        sources = json.loads(path.read_text()).get("sources")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        sources = None
    return sources if isinstance(sources, list) and sources else [dict(UNRECORDED_SOURCE)]


def derive_egox_meta(root: str | Path, tables: list[pa.Table] | None = None) -> dict:
    """``root``'s ``meta/egox.json`` content derived from ``meta/info.json`` and the data (``tables`` when already
    read), keeping the sources its existing file lists."""
    info = json.loads((Path(root) / INFO_FILE).read_text())
    tables = read_data_tables(root) if tables is None else tables
    return build_egox_meta(image_size(info), embodiment_counts(tables), recorded_sources(root))
