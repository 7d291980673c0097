"""Results of a run: one row per evaluated (target, variant, method) from lerobot-eval's ``eval_info.json``.

Success rate with a 95% Wilson interval; task score as the mean episode return (the EgoX env's reward is the
increase of the task score, so LeRobot's per-episode ``sum_reward`` is the episode's final score) with a 95%
Student-t interval; one rollout video per cell copied next to the tables.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from scipy import stats

from lerobot_egox.atomic_files import copy_atomically, write_text_atomically
from lerobot_egox.experiment.plans import EVAL_SEED, METHODS
from lerobot_egox.experiment.runner import (
    DONE,
    checkpointed_step,
    record_codes,
    stage_record,
    stage_status,
    stale_inputs,
)
from lerobot_egox.experiment.stages import CHECKPOINT, Stage

CONFIDENCE = 0.95
VIDEOS_DIR = "videos"


SCORE_RANGE = (0.0, 1.0)  # a task score is the fraction of the task done


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a success rate (scipy's ``binomtest``)."""
    interval = stats.binomtest(successes, n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(interval.low), float(interval.high)


def mean_interval(
    values: Sequence[float], confidence: float = CONFIDENCE, bounds: tuple[float, float] | None = None
) -> tuple[float, float] | None:
    """Student-t interval of a mean, cut to ``bounds`` (the range the values can take) when given; ``None`` for
    fewer than two values."""
    if len(values) < 2:
        return None
    mean, sem = sum(values) / len(values), stats.sem(values)
    if sem == 0:
        return mean, mean
    low, high = stats.t.interval(confidence, len(values) - 1, loc=mean, scale=sem)
    if bounds is not None:
        low, high = max(low, bounds[0]), min(high, bounds[1])
    return float(low), float(high)


def episode_metrics(eval_info: Path) -> tuple[list[bool], list[float], list[str]]:
    """Per-episode successes, scores and video paths of a lerobot-eval output, with a clear error if unusable."""
    info = json.loads(eval_info.read_text())
    successes, scores, videos = [], [], []
    for task in info.get("per_task", []):
        metrics = task["metrics"]
        successes += [bool(s) for s in metrics["successes"]]
        scores += [float(s) for s in metrics["sum_rewards"]]
        videos += metrics.get("video_paths", [])
    if not successes:
        raise ValueError(f"{eval_info}: no evaluated episode under per_task[*].metrics; re-run that eval stage")
    for episode, score in enumerate(scores):
        if not math.isfinite(score):
            raise ValueError(f"{eval_info}: episode {episode}, field sum_rewards: score {score} is not finite")
    return successes, scores, videos


def summarize(successes: Sequence[bool], scores: Sequence[float]) -> dict:
    """Success rate with its Wilson interval and mean score with its t interval of some episodes, and the
    per-episode values they come from."""
    n = len(successes)
    return {
        "success_rate": sum(successes) / n,
        "ci95": list(wilson_interval(sum(successes), n)),
        "score": sum(scores) / n,
        "score_ci95": mean_interval(scores, bounds=SCORE_RANGE),
        "n_episodes": n,
        "episode_successes": list(successes),
        "episode_scores": list(scores),
    }


def eval_summary(eval_info: Path, seed: int = EVAL_SEED) -> tuple[dict, list[str]]:
    """:func:`summarize` of one ``lerobot-eval`` run evaluated with ``--seed=seed``, with its episodes' seeds (its
    ``eval_info.json`` does not record them), and its rollout video paths."""
    successes, scores, videos = episode_metrics(eval_info)
    summary = summarize(successes, scores)
    summary |= {"seed": seed, "episode_seeds": [seed + i for i in range(len(successes))]}
    return summary, videos


def pooled_means(rows: Sequence[dict], methods: Sequence[str], comparison: str) -> list[dict]:
    """Per variant, each of ``methods`` over the targets on which every one of them was evaluated (so that they are
    compared on the same targets): :func:`summarize` of those cells' episodes pooled, one row per (variant, method)
    with ``targets`` listing them and the ``comparison``'s name; none for a variant with fewer than two such
    targets."""
    means = []
    for variant in dict.fromkeys(row["variant"] for row in rows):
        cells = {(r["embodiment"], r["task"], r["method"]): r for r in rows if r["variant"] == variant}
        targets = sorted(
            {(e, t) for e, t, _ in cells if all((e, t, method) in cells for method in methods)},
        )
        if len(targets) < 2:
            continue
        for method in methods:
            pooled = [cells[(e, t, method)] for e, t in targets]
            summary = summarize(
                [s for row in pooled for s in row["episode_successes"]],
                [s for row in pooled for s in row["episode_scores"]],
            )
            target_names = [f"{e}:{t}" for e, t in targets]
            means.append(
                {"comparison": comparison, "targets": target_names, "variant": variant, "method": method, **summary}
            )
    return means


def upstream_codes(stage: Stage, stages: dict[str, Stage], root: Path) -> list[dict | None]:
    """The distinct code fingerprints recorded by ``stage`` and every stage it depends on, each attempt of a resumed
    training included (``None``: not recorded)."""
    codes: list[dict | None] = []
    pending, seen = [stage.name], set()
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        seen.add(name)
        record = stage_record(stages[name], root) or {}
        codes += [code for code in record_codes(record) if code not in codes]
        pending += stages[name].inputs
    return codes


def evaluated_checkpoint(policy: Stage, root: Path) -> tuple[str, int]:
    """The checkpoint folder that ``checkpoints/last`` of a done train stage points to (relative to ``root``) and
    the training step LeRobot recorded in it."""
    last = (root / policy.output / CHECKPOINT).parent
    step = checkpointed_step(policy, root)
    if step is None:
        raise ValueError(
            f"{last / 'training_state'}: no training_step.json, so the evaluated checkpoint's step is unknown; "
            f"re-run {policy.name}"
        )
    return (last.resolve().relative_to(root.resolve()) / CHECKPOINT.name).as_posix(), step


def result_row(stage: Stage, stages: dict[str, Stage], root: Path) -> dict:
    """The results row of a done eval stage; its rollout video is copied to ``<root>/videos``. An evaluation whose
    inputs changed after it (a training, its pretraining or their data made again: :func:`runner.stale_inputs`) is
    refused."""
    summary, videos = eval_summary(root / stage.output / "eval_info.json")
    policy = stages[stage.inputs[0]]
    stale = stale_inputs(stage, root, stages)
    if stale:
        raise ValueError(
            f"{stage.name} ({stage.directory}) was made before {', '.join(stale)} (or what it was made from) was made "
            "again; run egox-experiment again to remake it"
        )
    checkpoint, step = evaluated_checkpoint(policy, root)
    info = stage.info
    row = {
        "embodiment": info["embodiment"],
        "task": info["task"],
        "variant": info["variant"],
        "method": info["method"],
        **summary,
        "checkpoint": checkpoint,
        "training_steps": step,
        "code": upstream_codes(stage, stages, root),
        "video": None,
    }
    if videos:
        source = Path(videos[0]) if Path(videos[0]).is_absolute() else root / videos[0]
        if source.is_file():
            target = Path(VIDEOS_DIR) / f"{info['embodiment']}_{info['task']}_{info['variant']}_{info['method']}.mp4"
            (root / VIDEOS_DIR).mkdir(exist_ok=True)
            copy_atomically(source, root / target)
            row["video"] = target.as_posix()
    return row


def collect_rows(stages: Sequence[Stage], root: Path) -> list[dict]:
    """Rows of every done eval stage, in the order of the plan; stale ones (see :func:`runner.stale_inputs`) are
    left out until they are made again."""
    by_name = {stage.name: stage for stage in stages}
    return [
        result_row(stage, by_name, root)
        for stage in stages
        if stage.kind == "eval" and stage_status(stage, root, by_name) == DONE
    ]


def _percent(value: float) -> str:
    return f"{100 * value:.0f}"


def _score(row: dict) -> str:
    interval = row.get("score_ci95")
    return f"{row['score']:.3f}" + (f" ({interval[0]:.3f}-{interval[1]:.3f})" if interval else "")


def markdown_table(rows: Sequence[dict]) -> str:
    """One line per (target, variant, method): success rate with its Wilson interval, score, episodes."""
    lines = [
        "| embodiment | task | variant | method | success % (95% Wilson) | score (95% t) | episodes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    order = {method: i for i, method in enumerate(METHODS)}
    for row in sorted(rows, key=lambda r: (r["embodiment"], r["task"], r["variant"], order[r["method"]])):
        low, high = row["ci95"]
        lines.append(
            f"| {row['embodiment']} | {row['task']} | {row['variant']} | {row['method']} | "
            f"{_percent(row['success_rate'])} ({_percent(low)}-{_percent(high)}) | {_score(row)} | "
            f"{row['n_episodes']} |"
        )
    return "\n".join(lines) + "\n"


def means_table(means: Sequence[dict]) -> str:
    """One line per (variant, method) of :func:`pooled_means`: pooled success with its Wilson interval, score with
    its t interval, the targets and episodes pooled."""
    lines = [
        "| comparison | variant | method | success % (95% Wilson) | score (95% t) | targets | episodes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in means:
        low, high = row["ci95"]
        lines.append(
            f"| {row['comparison']} | {row['variant']} | {row['method']} | "
            f"{_percent(row['success_rate'])} ({_percent(low)}-{_percent(high)})"
            f" | {_score(row)} | {', '.join(row['targets'])} | "
            f"{row['n_episodes']} |"
        )
    return "\n".join(lines) + "\n"


def write_results(rows: Sequence[dict], root: Path, header: str, means: Sequence[dict] = ()) -> None:
    """``results.json`` (the rows), ``means.json`` (the pooled means) and ``results.md`` (``header``, the table and,
    when there are any, the pooled means)."""
    write_text_atomically(root / "results.json", json.dumps(list(rows), indent=2) + "\n")
    write_text_atomically(root / "means.json", json.dumps(list(means), indent=2) + "\n")
    text = header.rstrip() + "\n\n" + markdown_table(rows)
    if means:
        text += "\nPooled over the targets that every method of a comparison was evaluated on:\n\n" + means_table(means)
    write_text_atomically(root / "results.md", text)
