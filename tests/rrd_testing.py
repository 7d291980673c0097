"""Reading a rerun recording back for the tests: every logged component per entity and frame."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path


def read_rrd(path: Path) -> dict[str, dict[str, dict[int | None, object]]]:
    """entity path -> component column (e.g. ``Scalars:scalars``) -> frame_index (None when static) -> value."""
    from rerun.experimental import RrdReader

    out: dict[str, dict[str, dict[int | None, object]]] = defaultdict(lambda: defaultdict(dict))
    for chunk in RrdReader(path).store().stream().to_chunks():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        frames = batch.column("frame_index").to_pylist() if "frame_index" in names else [None] * batch.num_rows
        for name in names:
            if ":" in name:
                for frame, value in zip(frames, batch.column(name).to_pylist(), strict=True):
                    out[str(chunk.entity_path)][name][frame] = value
    return out
