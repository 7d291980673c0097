"""Restoring what stock LeRobot dataset tools drop from an EgoX dataset: the per-embodiment statistics of
``meta/stats.json`` and ``meta/egox.json``, both recomputed from the data (``egox-validate --root DIR --repair``).

``lerobot-edit-dataset`` ``delete_episodes`` and ``split`` keep only the statistics of features, and no stock
operation copies ``meta/egox.json``. Both follow from the data columns, which every operation keeps; only the
conversion sources cannot be recovered once the file is gone (see :mod:`lerobot_egox.egox_meta`).
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_egox import layout
from lerobot_egox.atomic_files import write_text_atomically
from lerobot_egox.egox_meta import build_egox_meta, embodiment_counts, image_size, read_data_tables, recorded_sources
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.statistics import embodiment_stats
from lerobot_egox.validation import INFO_FILE, STATS_FILE, Violation, validate_dataset


def write_derived_meta(root: str | Path, sources: list[dict]) -> None:
    """Recompute ``root``'s per-embodiment statistics from its data into ``meta/stats.json`` (LeRobot's own entries
    are kept) and write its ``meta/egox.json`` with ``sources``."""
    from lerobot.datasets.io_utils import load_stats
    from lerobot.datasets.utils import serialize_dict

    root = Path(root)
    tables = read_data_tables(root)
    stats = {key: value for key, value in (load_stats(root) or {}).items() if "@" not in key}
    stats |= embodiment_stats(tables)
    info = json.loads((root / INFO_FILE).read_text())
    meta = build_egox_meta(image_size(info), embodiment_counts(tables), sources)
    write_text_atomically(root / STATS_FILE, json.dumps(serialize_dict(stats), indent=4))
    write_text_atomically(root / layout.EGOX_META_FILE, json.dumps(meta, indent=2))


def blocking_violations(violations: list[Violation]) -> list[Violation]:
    """The violations that restoring the derived metadata cannot fix."""
    return [violation for violation in violations if not violation.repairable]


def check_repairable(root: str | Path) -> None:
    """Raise :class:`EgoXDataError` naming the first violation of the dataset at ``root`` that restoring the derived
    metadata cannot fix; return when there is none."""
    blocking = blocking_violations(validate_dataset(root))
    if blocking:
        more = f" (and {len(blocking) - 1} more)" if len(blocking) > 1 else ""
        raise EgoXDataError(
            f"not a valid EgoX dataset: {blocking[0]}{more}; `egox-validate --root {root}` lists every problem",
            file=str(root),
        )


def repair_dataset(root: str | Path) -> list[Violation]:
    """Restore the per-embodiment statistics and ``meta/egox.json`` of the dataset at ``root`` from its data,
    keeping the sources its ``meta/egox.json`` lists, if any.

    Raises :class:`EgoXDataError` (see :func:`check_repairable`), writing nothing, when the dataset has violations
    that restoring cannot fix. Returns the violations found after the repair (empty on success)."""
    check_repairable(root)
    write_derived_meta(root, recorded_sources(root))
    return validate_dataset(root)
