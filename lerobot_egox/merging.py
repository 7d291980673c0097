"""Merging EgoX datasets with LeRobot's own aggregation, keeping ``meta/egox.json`` (which LeRobot's merge drops)."""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path

from lerobot_egox import layout
from lerobot_egox.dataset_writer import publish
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.validation import describe_error, validate_dataset


def merged_egox_meta(metas: list[dict], roots: list[Path] | None = None) -> dict:
    """The ``meta/egox.json`` of a merge: union of embodiments, summed episode counts, all sources.
    Raises :class:`EgoXDataError` naming each dataset's image size (of ``roots``, when given) if they differ."""
    sizes = [tuple(meta["image_size"]) for meta in metas]
    if len(set(sizes)) != 1:
        names = [str(root) for root in roots] if roots else [f"dataset {i}" for i in range(len(metas))]
        listing = ", ".join(f"{name} is {list(size)}" for name, size in zip(names, sizes, strict=True))
        raise EgoXDataError(f"image sizes differ ({listing}); convert to one size first", field="image_size")
    merged = dict(metas[0], embodiments={}, episodes={}, sources=[])
    for meta in metas:
        merged["embodiments"].update(meta["embodiments"])
        for name, counts in meta["episodes"].items():
            total = merged["episodes"].setdefault(name, {"episodes": 0, "frames": 0})
            total["episodes"] += counts["episodes"]
            total["frames"] += counts["frames"]
        merged["sources"].extend(meta["sources"])
    return merged


def _checked_egox_meta(root: Path) -> dict:
    """``root``'s ``meta/egox.json`` once ``egox-validate``'s checks pass on it, else :class:`EgoXDataError`."""
    violations = validate_dataset(root)
    if violations:
        more = f" (and {len(violations) - 1} more)" if len(violations) > 1 else ""
        raise EgoXDataError(
            f"not a valid EgoX dataset: {violations[0]}{more}; `egox-validate --root {root}` lists every problem",
            file=str(root),
        )
    return json.loads((root / layout.EGOX_META_FILE).read_text())


def merge_datasets(roots: list[str | Path], out_root: str | Path, repo_id: str | None = None) -> Path:
    """Merge EgoX datasets into ``out_root`` with ``lerobot.datasets.aggregate.aggregate_datasets``.

    Every input is validated first (``egox-validate``'s checks); any problem raises :class:`EgoXDataError` naming
    the dataset root and what is wrong. Per-embodiment statistics merge exactly through LeRobot's aggregation (see
    :mod:`lerobot_egox.statistics`); the result is written to a staging directory and renamed onto ``out_root``
    when complete, so a failure, an interruption included, leaves nothing under ``out_root``.
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    roots = [Path(r).absolute() for r in roots]
    out_root = Path(out_root).absolute()
    if not roots:
        raise EgoXDataError("no datasets to merge", file=str(out_root))
    if out_root.exists():
        raise EgoXDataError("already exists; merge into a new directory", file=str(out_root))
    metas = [_checked_egox_meta(root) for root in roots]
    merged_meta = merged_egox_meta(metas, roots)
    out_root.parent.mkdir(parents=True, exist_ok=True)
    staging = out_root.parent / f".{out_root.name}.partial-{uuid.uuid4().hex[:8]}"
    try:
        aggregate_datasets(
            repo_ids=[f"local/{root.name}" for root in roots],
            aggr_repo_id=repo_id or f"local/{out_root.name}",
            roots=roots,
            aggr_root=staging,
        )
        (staging / layout.EGOX_META_FILE).write_text(json.dumps(merged_meta, indent=2))
        publish(staging, out_root, overwrite=False)
    except BaseException as err:  # an interruption included: nothing may stay beside --out
        shutil.rmtree(staging, ignore_errors=True)
        if not isinstance(err, Exception):
            raise
        raise EgoXDataError(
            f"LeRobot's aggregation of {', '.join(str(r) for r in roots)} failed: {describe_error(err)}",
            file=str(out_root),
        ) from err
    return out_root
