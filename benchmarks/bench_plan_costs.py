"""Measured stage costs of an ``egox-experiment`` run next to the cost constants its plan's estimates use.

    .venv/bin/python benchmarks/bench_plan_costs.py --plan cpu --out outputs/exp_cpu

From each done stage's record (``stage.json``: the wall seconds of its last run, process start-up included):
- ``egox-collect`` frames/s: kept frames over the run less the plan's process start-up (failed attempts cost time
  and keep no frame), against ``COLLECT_FRAMES_PER_S``;
- ``lerobot-train`` seconds per step over the steps of its last run (a run resumed by a record too old to say from
  which step is left out), against the plan's ``step_s`` / ``pretrain_step_s``;
- ``lerobot-eval`` env steps/s of the evaluations in which no episode succeeded (so every episode ran the task's
  full length, as the estimate assumes), policy inference and video included, against
  ``1 / (1 / ENV_STEPS_PER_S + policy_step_s)``.
The medians per (embodiment, task) or policy are printed last. A stage that ran beside other work is slower: the
records do not say which did.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

from lerobot_egox.experiment.plans import COLLECT_FRAMES_PER_S, ENV_STEPS_PER_S, PLANS, PROCESS_START_S, Plan
from lerobot_egox.experiment.runner import stage_record
from lerobot_egox.experiment.stages import Stage, build_stages


def collect_rate(stage: Stage, record: dict, root: Path) -> float:
    """Kept frames per second of an ``egox-collect`` stage."""
    info = json.loads((root / stage.output / "meta" / "info.json").read_text())
    return info["total_frames"] / (record["seconds"] - PROCESS_START_S)


def train_step_s(stage: Stage, record: dict) -> float | None:
    """Seconds per step of a train stage's last run; ``None`` when its record cannot say how many steps it ran."""
    if "resumed_from_step" in record:
        first_step = record["resumed_from_step"] or 0
    elif len(record.get("attempts", [])) > 1:
        return None  # resumed, by a record from before resumed_from_step
    else:
        first_step = 0
    return (record["seconds"] - PROCESS_START_S) / (stage.info["steps"] - first_step)


def full_length_eval_rate(stage: Stage, record: dict, root: Path, plan: Plan) -> float | None:
    """Env steps per second of an evaluation in which every episode ran its full length, else ``None``."""
    info = json.loads((root / stage.output / "eval_info.json").read_text())
    successes = [s for task in info["per_task"] for s in task["metrics"]["successes"]]
    if any(successes):
        return None
    steps = len(successes) * plan.episode_steps(stage.info["task"], evaluation=True)
    return steps / (record["seconds"] - PROCESS_START_S)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plan", choices=sorted(PLANS), default="cpu")
    parser.add_argument("--out", type=Path, required=True, help="the run folder (egox-experiment --out)")
    args = parser.parse_args()
    plan = PLANS[args.plan]
    measured: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    planned: dict[str, dict[str, float]] = defaultdict(dict)
    print(f"{'stage':48s} {'measured':>10s} {'plan':>8s} {'ratio':>6s}")
    for stage in build_stages(plan):
        record = stage_record(stage, args.out)
        if record is None:
            continue
        pair = (stage.info.get("embodiment"), stage.info.get("task"))
        if stage.kind == "collect":
            group, what = "/".join(pair), "collect frames/s"
            value, constant = collect_rate(stage, record, args.out), COLLECT_FRAMES_PER_S[pair]
        elif stage.kind == "train":
            mixture = stage.info.get("mixture", False)
            policy = stage.info["policy_type"]
            group, what = policy + (" (mixture)" if mixture else ""), "train s/step"
            value = train_step_s(stage, record)
            constant = (plan.pretrain_step_s if mixture else {}).get(policy, plan.step_s[policy])
        elif stage.kind == "eval":
            group, what = "/".join(pair), "eval env steps/s, full length"
            value = full_length_eval_rate(stage, record, args.out, plan)
            constant = 1.0 / (1.0 / ENV_STEPS_PER_S[pair] + plan.policy_step_s)
        else:
            continue
        if value is None:
            continue
        measured[what][group].append(value)
        planned[what][group] = constant
        print(f"{stage.name:48s} {value:10.3f} {constant:8.3f} {value / constant:6.2f}")
    for what, groups in measured.items():
        print(f"\n## {what}: median of the run's stages against the plan")
        for group, values in sorted(groups.items()):
            median = statistics.median(values)
            constant = planned[what][group]
            print(f"{group:24s} {median:8.3f} {constant:8.3f} {median / constant:6.2f}  ({len(values)} stages)")


if __name__ == "__main__":
    main()
