"""Merging EgoX datasets with LeRobot's own aggregation, keeping ``meta/egox.json`` (which LeRobot's merge drops)."""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path

from lerobot_egox import layout
from lerobot_egox.dataset_writer import publish
from lerobot_egox.errors import EgoXDataError


def merged_egox_meta(metas: list[dict]) -> dict:
    """The ``meta/egox.json`` of a merge: union of embodiments, summed episode counts, all sources."""
    sizes = {tuple(meta["image_size"]) for meta in metas}
    if len(sizes) != 1:
        raise EgoXDataError(f"image sizes differ across datasets {sorted(sizes)}; convert to one size first")
    merged = dict(metas[0], embodiments={}, episodes={}, sources=[])
    for meta in metas:
        merged["embodiments"].update(meta["embodiments"])
        for name, counts in meta["episodes"].items():
            total = merged["episodes"].setdefault(name, {"episodes": 0, "frames": 0})
            total["episodes"] += counts["episodes"]
            total["frames"] += counts["frames"]
        merged["sources"].extend(meta["sources"])
    return merged


def merge_datasets(roots: list[str | Path], out_root: str | Path, repo_id: str | None = None) -> Path:
    """Merge EgoX datasets into ``out_root`` with ``lerobot.datasets.aggregate.aggregate_datasets``.

    Per-embodiment statistics merge exactly through LeRobot's aggregation (see :mod:`lerobot_egox.statistics`);
    the result is written to a staging directory and renamed onto ``out_root`` when complete.
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    roots = [Path(r).absolute() for r in roots]
    out_root = Path(out_root).absolute()
    if out_root.exists():
        raise FileExistsError(f"{out_root} already exists")
    metas = []
    for root in roots:
        meta_path = root / layout.EGOX_META_FILE
        if not meta_path.exists():
            raise EgoXDataError("not an EgoX dataset (meta/egox.json missing)", file=str(root))
        metas.append(json.loads(meta_path.read_text()))
    staging = out_root.parent / f".{out_root.name}.partial-{uuid.uuid4().hex[:8]}"
    try:
        aggregate_datasets(
            repo_ids=[f"local/{root.name}" for root in roots],
            aggr_repo_id=repo_id or f"local/{out_root.name}",
            roots=roots,
            aggr_root=staging,
        )
        (staging / layout.EGOX_META_FILE).write_text(json.dumps(merged_egox_meta(metas), indent=2))
        publish(staging, out_root, overwrite=False)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out_root
