"""``egox-report EVAL_OR_EXPERIMENT_DIR... [--out DIR]``: success rates and task scores, as JSON, a table and a plot.

Each input is a ``lerobot-eval --env.type=egox`` output (a folder with ``eval_info.json``; the embodiment, task and
variant come from the task group the env reports under, e.g. ``xarm7_sort_id``) or an ``egox-experiment`` run (a
folder with ``results.json``). Per evaluation: ``success_rate`` with its 95% Wilson interval ``ci95``, ``score``
(the mean final task score: the EgoX env's reward is the increase of the task score, so LeRobot's per-episode
``sum_reward`` is the episode's final score) with its 95% Student-t interval ``score_ci95``, and ``n_episodes``.
Writes DIR/report.json (one row per evaluation), DIR/report.md (the table it prints) and DIR/report.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from lerobot_egox.envs.configuration_egox import split_task_group_name
from lerobot_egox.experiment.figures import plot_methods
from lerobot_egox.experiment.results import eval_summary

EVAL_INFO_FILE = "eval_info.json"
EXPERIMENT_RESULTS_FILE = "results.json"
DEFAULT_OUT = Path("egox_report")
SUMMARY_KEYS = ("success_rate", "ci95", "score", "score_ci95", "n_episodes")


def lerobot_eval_default_seed() -> int | None:
    """The ``--seed`` lerobot-eval runs with when none is given (its episodes use seed, seed + 1, ...)."""
    from lerobot.configs.eval import EvalPipelineConfig

    return {field.name: field.default for field in dataclasses.fields(EvalPipelineConfig)}["seed"]


def _read_json(path: Path, expected: type) -> dict | list:
    try:
        value = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error}); re-run the command that wrote it") from None
    if not isinstance(value, expected):
        raise ValueError(f"{path}: expected a JSON {expected.__name__}; re-run the command that wrote it")
    return value


def distinct_run_names(inputs: Sequence[Path]) -> list[str]:
    """A name per input folder: its own name, or as many of its parents as tell it from the others
    (``eval/act_z1-1a/eval`` and ``eval/mxt_z1-2b/eval`` are ``act_z1-1a/eval`` and ``mxt_z1-2b/eval``)."""
    paths = [path.resolve() for path in inputs]
    twice = sorted({str(path) for path in paths if paths.count(path) > 1})
    if twice:
        raise ValueError(f"{', '.join(twice)}: given more than once")
    depth = 1
    while True:
        names = ["/".join(path.parts[-depth:]) for path in paths]
        if len(set(names)) == len(names):
            return names
        depth += 1


def eval_row(eval_dir: Path, seed: int | None, run: str) -> dict:
    """The report row of one ``lerobot-eval`` output evaluated with ``--seed=seed``, named ``run``."""
    eval_info = eval_dir / EVAL_INFO_FILE
    tasks = _read_json(eval_info, dict).get("per_task", [])
    if any("task_group" not in task or "metrics" not in task for task in tasks):
        raise ValueError(f"{eval_info}: a per_task entry has no task_group or metrics; re-run lerobot-eval")
    groups = sorted({task["task_group"] for task in tasks})
    if len(groups) != 1:
        raise ValueError(f"{eval_info}: field per_task[*].task_group: expected one EgoX env, found {groups}")
    try:
        embodiment, task, variant = split_task_group_name(groups[0])
    except ValueError as error:
        raise ValueError(f"{eval_info}: field per_task[*].task_group: {error}") from None
    try:
        summary, _ = eval_summary(eval_info, seed=seed)
    except KeyError as error:
        raise ValueError(
            f"{eval_info}: field per_task[*].metrics.{error.args[0]} is missing; re-run lerobot-eval"
        ) from None
    return {
        "source": str(eval_dir),
        "run": run,
        "embodiment": embodiment,
        "task": task,
        "variant": variant,
        "method": None,
        **summary,
    }


def experiment_rows(experiment_dir: Path, prefix: str | None) -> list[dict]:
    """The report rows of an ``egox-experiment`` run (its ``results.json`` rows); a row's run is its method, after
    ``prefix/`` when given (several experiments in one report)."""
    results = experiment_dir / EXPERIMENT_RESULTS_FILE
    rows = _read_json(results, list)
    required = ("embodiment", "task", "variant", "method", *SUMMARY_KEYS)
    for index, row in enumerate(rows):
        missing = [key for key in required if key not in row] if isinstance(row, dict) else list(required)
        if missing:
            raise ValueError(
                f"{results}: row {index} has no field {', '.join(missing)}; re-run egox-experiment on that folder "
                "to rewrite its results"
            )
    return [
        {
            "source": str(experiment_dir),
            "run": f"{prefix}/{row['method']}" if prefix else row["method"],
            **row,
        }
        for row in rows
    ]


def collect_report_rows(inputs: Sequence[Path], seed: int | None) -> list[dict]:
    """One row per evaluation of every input folder, in the order given."""
    rows: list[dict] = []
    several_experiments = sum((path / EXPERIMENT_RESULTS_FILE).is_file() for path in inputs) > 1
    for path, name in zip(inputs, distinct_run_names(inputs), strict=True):
        if (path / EVAL_INFO_FILE).is_file():
            rows.append(eval_row(path, seed, name))
        elif (path / EXPERIMENT_RESULTS_FILE).is_file():
            rows += experiment_rows(path, prefix=name if several_experiments else None)
        else:
            raise FileNotFoundError(
                f"{path}: has neither {EVAL_INFO_FILE} (a lerobot-eval --output_dir) nor {EXPERIMENT_RESULTS_FILE} "
                "(an egox-experiment --out folder)"
            )
    return rows


def _interval(bounds: Sequence[float] | None, scale: float, digits: int) -> str:
    return "n/a" if bounds is None else f"{scale * bounds[0]:.{digits}f}-{scale * bounds[1]:.{digits}f}"


def report_table(rows: Sequence[dict]) -> str:
    """A markdown table: one line per evaluation with success rate and score, each with its 95% interval."""
    lines = [
        "| run | embodiment | task | variant | success % (95% Wilson) | score (95% t) | episodes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['run']} | {row['embodiment']} | {row['task']} | {row['variant']} | "
            f"{100 * row['success_rate']:.0f} ({_interval(row['ci95'], 100, 0)}) | "
            f"{row['score']:.3f} ({_interval(row['score_ci95'], 1, 3)}) | {row['n_episodes']} |"
        )
    return "\n".join(lines) + "\n"


def write_report(rows: Sequence[dict], out: Path) -> None:
    """``report.json``, ``report.md`` and ``report.png`` (success and score per target and variant, one bar per run)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(list(rows), indent=2) + "\n")
    (out / "report.md").write_text(report_table(rows))
    runs = list(dict.fromkeys(row["run"] for row in rows))
    by_run = [{**row, "method": row["run"]} for row in rows]
    plot_methods(by_run, runs, out / "report.png", "success rate and task score")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="egox-report", description=__doc__.split("\n\n")[0])
    parser.add_argument("inputs", nargs="+", type=Path, metavar="EVAL_OR_EXPERIMENT_DIR")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT})")
    parser.add_argument(
        "--seed",
        type=int,
        default=lerobot_eval_default_seed(),
        help="the --seed the lerobot-eval runs were given, recorded with their rows (default: lerobot-eval's)",
    )
    args = parser.parse_args(argv)
    try:
        rows = collect_report_rows(args.inputs, args.seed)
    except (OSError, ValueError) as error:
        print(f"egox-report: {error}", file=sys.stderr)
        return 1
    write_report(rows, args.out)
    print(report_table(rows), end="")
    print(f"wrote {args.out / 'report.json'}, {args.out / 'report.md'} and {args.out / 'report.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
