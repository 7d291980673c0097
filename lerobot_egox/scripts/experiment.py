"""``egox-experiment --plan {smoke,cpu,paper} --out DIR``: the paper's Fig. 3 and Fig. 4 protocol in simulation.

Demos come from ``egox-collect``, mixtures from ``egox-merge``, every training from ``lerobot-train`` and every
evaluation from ``lerobot-eval``, each run as a subprocess in DIR. Each stage is cached under DIR by a key of its
command and its inputs' keys and skipped when done (and made again when an input was made again after it); a killed
run resumes (trainings from their last checkpoint). Outputs: DIR/results.json, DIR/results.md, DIR/means.json,
DIR/plan.json, DIR/stages.json (the record of every done stage: wall time, estimate, code), DIR/fig3.png,
DIR/fig4.png and DIR/videos/. See docs/experiments.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from lerobot_egox.atomic_files import write_text_atomically
from lerobot_egox.commands import CommandError
from lerobot_egox.experiment.figures import POOLED_LABEL, plot_methods
from lerobot_egox.experiment.plans import (
    EVAL_SEED,
    FIG3_METHODS,
    FIG4_METHODS,
    PLANS,
    TRAIN_SEED,
    Plan,
    Target,
)
from lerobot_egox.experiment.provenance import code_fingerprint, describe_fingerprint
from lerobot_egox.experiment.results import collect_rows, pooled_means, write_results
from lerobot_egox.experiment.runner import (
    DONE,
    STALE,
    RunFolderBusy,
    describe,
    run_folder_lock,
    run_stages,
    stage_records,
    stage_status,
)
from lerobot_egox.experiment.stages import STAGE_KINDS, Stage, build_stages
from lerobot_egox.scripts.flags import add_flag


def seeds_record(plan: Plan) -> dict:
    """The seeds of a run: collection, training and evaluation (disjoint collection and evaluation ranges)."""
    return {
        "collect": list(plan.collect_seeds()),
        "train": TRAIN_SEED,
        "eval": [EVAL_SEED, EVAL_SEED + plan.eval_episodes - 1],
    }


def write_plan_record(plan: Plan, stages: list[Stage], root: Path) -> None:
    record = {
        "plan": {**asdict(plan), "targets": [str(t) for t in plan.targets]},
        "seeds": seeds_record(plan),
        "code": code_fingerprint(),
        "stages": [{"name": s.name, "key": s.key, "directory": s.directory} for s in stages],
    }
    write_text_atomically(root / "plan.json", json.dumps(record, indent=2) + "\n")


def check_report_folder(plan: Plan, root: Path) -> None:
    """A folder to report on: one that a run of this plan and these targets wrote (its ``plan.json``)."""
    record = root / "plan.json"
    if not record.is_file():
        raise ValueError(f"{record}: missing; --report_only needs the folder of an egox-experiment run")
    written = json.loads(record.read_text())["plan"]
    asked = {"name": plan.name, "targets": [str(t) for t in plan.targets]}
    if {key: written.get(key) for key in asked} != asked:
        raise ValueError(
            f"{root} holds a run of plan {written.get('name')!r} on {written.get('targets')}, not {asked['name']!r} "
            f"on {asked['targets']}: give the run's --plan and --targets"
        )


def report(plan: Plan, stages: list[Stage], root: Path) -> list[dict]:
    """Write results.json, results.md, means.json, fig3.png and fig4.png from every eval stage done so far, and
    stages.json from every done stage."""
    rows = collect_rows(stages, root)
    write_text_atomically(root / "stages.json", json.dumps(stage_records(stages, root), indent=1) + "\n")
    seeds = seeds_record(plan)
    evals = [s for s in stages if s.kind == "eval"]
    plan_stages = {s.name: s for s in stages}
    statuses = [stage_status(s, root, plan_stages) for s in evals]
    missing, stale = sum(status != DONE for status in statuses), sum(status == STALE for status in statuses)
    header = (
        f"# egox-experiment, plan `{plan.name}`\n\n{plan.description}.\n\n"
        f"Targets: {', '.join(str(t) for t in plan.targets)}. "
        f"Pretraining: {plan.pretraining} (held out: "
        + ("every target at once" if plan.pretraining == "shared" else "each target in its own pretraining")
        + f"). Demos: {plan.target_demos} per target, {plan.pretrain_demos} per pretraining (embodiment, task). "
        f"Seeds: collection {seeds['collect'][0]}-{seeds['collect'][1]}, training {seeds['train']}, "
        f"evaluation {seeds['eval'][0]}-{seeds['eval'][1]}.\n"
    )
    codes = sorted({describe_fingerprint(code) for row in rows for code in row["code"]})
    if codes:
        header += f"\nCode that made the stages of these results: {'; '.join(codes)}.\n"
    if missing:
        header += f"\n{missing} of {len(evals)} evaluations not run yet"
        header += f" ({stale} of them stale: made before an input was made again).\n" if stale else ".\n"
    title = f"plan {plan.name}"
    fig4_rows = [row for row in rows if Target(row["embodiment"], row["task"]).in_fig4]
    comparisons = (
        ("fig3", rows, FIG3_METHODS, f"Fig. 3: pretraining ({title})"),
        ("fig4", fig4_rows, FIG4_METHODS, f"Fig. 4: embodiment dreaming on Scoop ({title})"),
    )
    means = [mean for name, cells, methods, _ in comparisons for mean in pooled_means(cells, methods, name)]
    write_results(rows, root, header, means)
    for name, cells, methods, figure_title in comparisons:
        pooled = [{**mean, "label": POOLED_LABEL} for mean in means if mean["comparison"] == name]
        if not plot_methods([*cells, *pooled], methods, root / f"{name}.png", figure_title):
            (root / f"{name}.png").unlink(missing_ok=True)  # an earlier run's figure would no longer match the results
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="egox-experiment", description=__doc__.split("\n\n")[0])
    parser.add_argument("--plan", required=True, choices=sorted(PLANS))
    parser.add_argument("--out", required=True, type=Path, help="run folder: every stage and result goes here")
    parser.add_argument("--targets", default=None, help="E:T,... instead of the plan's targets (xarm7:scoop,z1:sort)")
    add_flag(
        parser,
        "--dry_run",
        deprecated="--dry-run",
        action="store_true",
        help="print the stages and the estimated time, run nothing",
    )
    add_flag(
        parser,
        "--max_hours",
        deprecated="--max-hours",
        type=float,
        default=None,
        help="start no stage that would end past this budget",
    )
    parser.add_argument(
        "--only",
        default=None,
        help=f"comma-separated stage kinds to run (of {', '.join(STAGE_KINDS)}), e.g. collect: the data first",
    )
    add_flag(parser, "--no_progress", deprecated="--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--report_only",
        action="store_true",
        help="run nothing: write results.json/md, means.json and the figures of the stages done in --out",
    )
    args = parser.parse_args(argv)

    if args.report_only and (args.dry_run or args.only or args.max_hours is not None):
        parser.error("--report_only runs nothing: it takes none of --dry_run, --only and --max_hours")
    plan = PLANS[args.plan]
    if args.targets:
        try:
            plan = plan.with_targets(tuple(dict.fromkeys(Target.parse(t) for t in args.targets.split(","))))
        except ValueError as error:
            parser.error(str(error))
    stages = build_stages(plan)
    selected = stages
    if args.only:
        kinds = args.only.split(",")
        if set(kinds) - set(STAGE_KINDS):
            parser.error(f"--only takes stage kinds of {list(STAGE_KINDS)}, got {args.only!r}")
        selected = [stage for stage in stages if stage.kind in kinds]
    root = args.out.absolute()
    if args.dry_run:
        print(describe(selected, root, plan_stages=stages))
        print(f"costs: {plan.cost_source}")
        return 0
    try:
        if args.report_only:
            check_report_folder(plan, root)
            rows = report(plan, stages, root)  # reads done stages only, so it may run beside a run of the folder
        else:
            root.mkdir(parents=True, exist_ok=True)
            with run_folder_lock(root):
                write_plan_record(plan, stages, root)
                run_stages(selected, root, max_hours=args.max_hours, progress=not args.no_progress, plan_stages=stages)
                rows = report(plan, stages, root)
    except (CommandError, RunFolderBusy, ValueError) as error:
        print(f"egox-experiment: {error}", file=sys.stderr)
        return 1
    figures = " and ".join(str(root / name) for name in ("fig3.png", "fig4.png") if (root / name).is_file())
    print(f"{len(rows)} results in {root / 'results.md'}" + (f", figures {figures}" if figures else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
