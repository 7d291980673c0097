"""Merging EgoX datasets with LeRobot's own aggregation, writing the ``meta/egox.json`` that LeRobot's merge drops.

Inputs straight out of stock ``lerobot-edit-dataset`` operations are accepted: what those drop (per-embodiment
statistics, ``meta/egox.json``) is not needed from the inputs, because the merged dataset's per-embodiment statistics
and ``meta/egox.json`` are recomputed from its data (:func:`lerobot_egox.repair.write_derived_meta`).
"""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path

from lerobot_egox.dataset_writer import publish
from lerobot_egox.egox_meta import image_size, recorded_sources
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.repair import check_repairable, write_derived_meta
from lerobot_egox.validation import INFO_FILE, describe_error


def _check_image_sizes(roots: list[Path]) -> None:
    """Raise :class:`EgoXDataError` naming each dataset's image size if they differ."""
    sizes = [image_size(json.loads((root / INFO_FILE).read_text())) for root in roots]
    if len(set(sizes)) != 1:
        listing = ", ".join(f"{root} is {list(size)}" for root, size in zip(roots, sizes, strict=True))
        raise EgoXDataError(f"image sizes differ ({listing}); convert to one size first", field="image_size")


def merge_datasets(roots: list[str | Path], out_root: str | Path, repo_id: str | None = None) -> Path:
    """Merge EgoX datasets into ``out_root`` with ``lerobot.datasets.aggregate.aggregate_datasets``.

    Every input is validated first (``egox-validate``'s checks); any problem the merge cannot restore raises
    :class:`EgoXDataError` naming the dataset root and what is wrong. The merged per-embodiment statistics and
    ``meta/egox.json`` (listing every input's sources) are recomputed from the merged data; the result is written to
    a staging directory and renamed onto ``out_root`` when complete, so a failure, an interruption included, leaves
    nothing under ``out_root``.
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    roots = [Path(r).absolute() for r in roots]
    out_root = Path(out_root).absolute()
    if not roots:
        raise EgoXDataError("no datasets to merge", file=str(out_root))
    if out_root.exists():
        raise EgoXDataError("already exists; merge into a new directory", file=str(out_root))
    for root in roots:
        check_repairable(root)
    _check_image_sizes(roots)
    sources = [source for root in roots for source in recorded_sources(root)]
    out_root.parent.mkdir(parents=True, exist_ok=True)
    staging = out_root.parent / f".{out_root.name}.partial-{uuid.uuid4().hex[:8]}"
    try:
        aggregate_datasets(
            repo_ids=[f"local/{root.name}" for root in roots],
            aggr_repo_id=repo_id or f"local/{out_root.name}",
            roots=roots,
            aggr_root=staging,
        )
        write_derived_meta(staging, sources)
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
