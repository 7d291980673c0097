"""Publishing an EgoX dataset to the Hugging Face hub through ``LeRobotDataset.push_to_hub``, with an EgoX card."""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_egox import layout

EGOX_TAGS = ("egox", "egocentric", "cross-embodiment")


def dataset_card_text(meta: dict) -> str:
    """The EgoX part of the dataset card: schema version, embodiments, frame convention, layout and source."""
    embodiments = meta.get("embodiments", {})
    episodes = meta.get("episodes", {})
    lines = [
        f"An EgoX dataset (EgoX schema version {meta['egox_schema']}, robot_type `{meta['robot_type']}`, "
        f"{meta['fps']} fps, images {meta['image_size'][0]}x{meta['image_size'][1]}).",
        "",
        "**Embodiments:** "
        + ", ".join(
            f"`{name}` (id {desc['id']}, {episodes.get(name, {}).get('episodes', '?')} episodes)"
            for name, desc in sorted(embodiments.items())
        ),
        "",
        f"**Frame convention:** {meta['frame_convention']}",
        "",
        f"**Layout:** `{layout.STATE_KEY}` and `{layout.ACTION_KEY}` are fixed named slots, with per-dimension "
        f"0/1 masks in `{layout.STATE_MASK_KEY}` and `{layout.ACTION_MASK_KEY}` and the embodiment in "
        f"`{layout.EMBODIMENT_ID_KEY}`; `meta/egox.json` describes the slots, per-embodiment statistics over "
        "valid dimensions are in `meta/stats.json` under `<feature>@<embodiment>`.",
        "",
        "**Source:** "
        + "; ".join(
            f"{s['source']} (settings: `{json.dumps(s.get('settings', {}), sort_keys=True)}`)"
            for s in meta.get("sources", [])
        ),
    ]
    return "\n".join(lines)


def push_dataset(
    root: str | Path,
    repo_id: str,
    *,
    private: bool | None = None,
    branch: str | None = None,
    tags: list[str] | None = None,
    license: str = "apache-2.0",
) -> None:
    """Upload the EgoX dataset at ``root`` as ``repo_id`` with LeRobot's own push and an EgoX dataset card."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    meta = json.loads((root / layout.EGOX_META_FILE).read_text())
    dataset = LeRobotDataset(repo_id, root=root)
    dataset.push_to_hub(
        branch=branch,
        tags=[*EGOX_TAGS, *(f"embodiment:{name}" for name in sorted(meta.get("embodiments", {}))), *(tags or [])],
        license=license,
        private=private,
        dataset_description=dataset_card_text(meta),
    )
