"""Publishing an EgoX dataset to the Hugging Face hub through ``LeRobotDataset.push_to_hub``, with an EgoX card."""

from __future__ import annotations

import json
from pathlib import Path

import lerobot_egox
from lerobot_egox import layout
from lerobot_egox.envs.configuration_egox import task_group_name
from lerobot_egox.envs.registration import SIMULATED, VARIANTS

EGOX_TAGS = ("egox", "egocentric", "cross-embodiment")


def _statistics_line(name: str, stats: dict) -> str:
    keys = [layout.embodiment_stats_key(key, name) for key in (layout.STATE_KEY, layout.ACTION_KEY)]
    present = [f"`{key}`" for key in keys if key in stats]
    return ", ".join(present) if present else "none: run `egox-validate` on a local copy"


def _example_env(meta: dict) -> tuple[str, str, str] | None:
    """(embodiment, task, variant) to evaluate a policy trained on the dataset: the one egox-collect recorded, else
    the first simulated embodiment's first task in distribution."""
    for source in meta.get("sources", []):
        settings = source.get("settings", {})
        if {"embodiment", "task", "variant"} <= set(settings) and settings["embodiment"] in SIMULATED:
            return settings["embodiment"], settings["task"], settings["variant"]
    simulated = [name for name in sorted(meta.get("embodiments", {})) if SIMULATED.get(name)]
    return (simulated[0], SIMULATED[simulated[0]][0], VARIANTS[0]) if simulated else None


def _usage(repo_id: str, meta: dict) -> list[str]:
    name = repo_id.split("/")[-1]
    lines = [
        "## Use it",
        "",
        f"Install the EgoX plugin for LeRobot (`pip install {lerobot_egox.DISTRIBUTION}`), which registers the policy "
        "types `mxt_plus` and `mxt` and the MuJoCo env type `egox`, then train and evaluate with LeRobot's own "
        "commands; any LeRobot policy (e.g. `--policy.type=act`) trains on it as well.",
        "",
        "```bash",
        f"pip install {lerobot_egox.DISTRIBUTION}",
        f"lerobot-train --policy.type=mxt_plus --dataset.repo_id={repo_id} --policy.device=cpu \\",
        f"  --policy.push_to_hub=false --steps=20000 --batch_size=32 --output_dir=outputs/mxt_plus_{name}",
    ]
    example = _example_env(meta)
    if example:
        embodiment, task, variant = example
        group = task_group_name(embodiment, task, variant)
        lines += [
            f"lerobot-eval --policy.path=outputs/mxt_plus_{name}/checkpoints/last/pretrained_model \\",
            f"  --policy.device=cpu --env.type=egox --env.embodiment={embodiment} --env.task={task} "
            f"--env.variant={variant} \\",
            f"  --eval.n_episodes=50 --eval.batch_size=2 --output_dir=outputs/eval_{group}",
            f"egox-report outputs/eval_{group}",
        ]
    lines += [
        "```",
        "",
        "`egox-report` gives the success rate and the task score (LeRobot's `avg_sum_reward`: the env's reward is "
        "the increase of the task score), each with its 95% interval. `egox-validate --root DIR` checks a local copy "
        "against the EgoX contract.",
    ]
    return lines


def dataset_card_text(meta: dict, stats: dict, repo_id: str) -> str:
    """The EgoX part of the dataset card: schema version, embodiments with their episodes, frames and
    per-embodiment statistics, frame convention, layout, source, and how to install, train and evaluate."""
    embodiments = meta.get("embodiments", {})
    episodes = meta.get("episodes", {})
    lines = [
        f"An EgoX dataset (EgoX schema version {meta['egox_schema']}, robot_type `{meta['robot_type']}`, "
        f"{meta['fps']} fps, images {meta['image_size'][0]}x{meta['image_size'][1]}).",
        "",
        "| embodiment | id | episodes | frames | per-embodiment statistics |",
        "| --- | --- | --- | --- | --- |",
        *(
            f"| `{name}` | {desc['id']} | {episodes.get(name, {}).get('episodes', '?')} | "
            f"{episodes.get(name, {}).get('frames', '?')} | {_statistics_line(name, stats)} |"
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
        "",
        *_usage(repo_id, meta),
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
        dataset_description=dataset_card_text(meta, dataset.meta.stats, repo_id),
    )
