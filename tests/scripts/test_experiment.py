"""The smoke plan end to end (collect, merge, pretrain, finetune, eval through the stock CLIs), then caching,
resuming and the dry run on its outputs without running it again."""

import json
import os
from pathlib import Path

import pytest

from lerobot_egox.commands import CommandError, console_script
from lerobot_egox.experiment.figures import POOLED_LABEL
from lerobot_egox.experiment.plans import FIG3_METHODS, PLANS, Target
from lerobot_egox.experiment.results import summarize, wilson_interval
from lerobot_egox.experiment.runner import (
    DONE,
    PENDING,
    RESUMABLE,
    STALE,
    run_stage,
    run_stages,
    stage_command,
    stage_status,
)
from lerobot_egox.experiment.stages import Stage, build_stages
from lerobot_egox.scripts import experiment
from lerobot_egox.scripts.experiment import main

STOCK_TOOLS = {"egox-collect", "egox-merge", "lerobot-train", "lerobot-eval"}

# With `make test`'s `--dist loadgroup`, one worker runs the smoke plan once and these tests on it in file order
# (the last one interrupts a training).
pytestmark = pytest.mark.xdist_group("smoke_run")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("experiment") / "smoke"
    assert main(["--plan", "smoke", "--out", str(root), "--no_progress"]) == 0
    return root


def test_smoke_plan_writes_results_figures_and_videos(smoke_run):
    rows = json.loads((smoke_run / "results.json").read_text())
    cells = {(r["method"], r["variant"]) for r in rows}
    methods = ("act", "mxt_plus_scratch", "mxt_plus_pretrained", "mxt_pretrained")
    assert cells == {(m, v) for m in methods for v in ("id", "ood")}
    for row in rows:
        assert {
            "embodiment",
            "task",
            "variant",
            "method",
            "success_rate",
            "ci95",
            "score",
            "n_episodes",
            "seed",
            "checkpoint",
        } <= set(row)
        assert (row["embodiment"], row["task"], row["n_episodes"]) == ("z1", "scoop", 1)
        assert row["ci95"] == pytest.approx(wilson_interval(sum(row["episode_successes"]), row["n_episodes"]))
        assert (smoke_run / row["checkpoint"] / "model.safetensors").is_file()
        assert (smoke_run / row["video"]).stat().st_size > 0
    assert "| z1 | scoop | ood | mxt_plus_pretrained |" in (smoke_run / "results.md").read_text()
    for figure in ("fig3.png", "fig4.png"):
        assert (smoke_run / figure).read_bytes()[:4] == b"\x89PNG"


def test_every_stage_ran_a_stock_cli_and_seeds_are_recorded(smoke_run):
    records = [json.loads(p.read_text()) for p in smoke_run.glob("*/*/stage.json")]
    assert len(records) == len(build_stages(PLANS["smoke"]))
    assert {r["command"][0] for r in records} == STOCK_TOOLS
    seeds = json.loads((smoke_run / "plan.json").read_text())["seeds"]
    assert seeds["collect"][1] < seeds["eval"][0]
    stages = build_stages(PLANS["smoke"])
    published = json.loads((smoke_run / "stages.json").read_text())
    assert published == [json.loads((smoke_run / s.directory / "stage.json").read_text()) for s in stages]


def test_a_second_run_skips_every_done_stage(smoke_run):
    stages = build_stages(PLANS["smoke"])
    assert run_stages(stages, smoke_run, progress=False) == []


def test_report_only_rewrites_the_results_and_runs_nothing(smoke_run, monkeypatch, tmp_path):
    expected = json.loads((smoke_run / "results.json").read_text())
    for name in ("results.json", "results.md", "means.json", "stages.json", "fig3.png"):
        (smoke_run / name).unlink()
    monkeypatch.setattr(experiment, "run_stages", lambda *args, **kwargs: pytest.fail("--report_only ran stages"))
    assert main(["--plan", "smoke", "--out", str(smoke_run), "--report_only"]) == 0
    assert json.loads((smoke_run / "results.json").read_text()) == expected
    assert (smoke_run / "fig3.png").read_bytes()[:4] == b"\x89PNG" and (smoke_run / "results.md").is_file()
    assert len(json.loads((smoke_run / "stages.json").read_text())) == len(build_stages(PLANS["smoke"]))
    assert main(["--plan", "smoke", "--out", str(tmp_path / "nothing"), "--report_only"]) == 1
    assert not (tmp_path / "nothing").exists()
    before = (smoke_run / "results.json").read_text()
    assert main(["--plan", "smoke", "--out", str(smoke_run), "--report_only", "--targets", "xarm7:sort"]) == 1
    assert (smoke_run / "results.json").read_text() == before  # another plan's report would have emptied it


def test_dry_run_lists_stages_with_status_and_estimate_and_runs_nothing(smoke_run, tmp_path, capsys):
    assert main(["--plan", "smoke", "--out", str(smoke_run), "--dry_run"]) == 0
    done = capsys.readouterr().out
    n = len(build_stages(PLANS["smoke"]))
    assert f"{n} stages, {n} done; estimated time for the rest on this machine: 0m00s" in done
    fresh = tmp_path / "fresh"
    assert main(["--plan", "smoke", "--out", str(fresh), "--dry_run", "--targets", "xarm7:sort"]) == 0
    out = capsys.readouterr().out
    assert "0 done" in out and "collect/xarm7_sort_1" in out and "$ lerobot-eval" in out
    assert "mxt_pretrained" not in out  # Sort is not in Fig. 4
    assert not fresh.exists()


def test_an_interrupted_training_resumes_from_its_last_checkpoint(smoke_run, capsys):
    stage = next(s for s in build_stages(PLANS["smoke"]) if s.name == "train/mxt_plus_scratch/z1_scoop")
    checkpoints = smoke_run / stage.output / "checkpoints"
    # as if killed after the step-1 checkpoint: no record, no step-2 checkpoint
    (smoke_run / stage.directory / "stage.json").unlink()
    for leftover in (checkpoints / "000002").rglob("*"):
        if leftover.is_file():
            leftover.unlink()
    for folder in sorted((checkpoints / "000002").rglob("*"), reverse=True):
        folder.rmdir()
    (checkpoints / "000002").rmdir()
    (checkpoints / "last").unlink()
    os.symlink("000001", checkpoints / "last")
    assert stage_status(stage, smoke_run) == RESUMABLE
    assert stage_command(stage, smoke_run)[1:] == [
        "--resume=true",
        f"--config_path={stage.output}/checkpoints/last/pretrained_model/train_config.json",
    ]
    run_stage(stage, smoke_run)
    assert (checkpoints / "last").resolve().name == "000002"
    record = json.loads((smoke_run / stage.directory / "stage.json").read_text())
    assert len(record["attempts"]) == 2 and record["attempts"][-1] == record["code"]  # the killed run and the resume
    # its evaluations were made from the earlier training: stale, and the only stages a run would make again
    plan = {s.name: s for s in build_stages(PLANS["smoke"])}
    again = [s.name for s in plan.values() if stage_status(s, smoke_run, plan) != DONE]
    assert again == [f"eval/mxt_plus_scratch/z1_scoop/{v}" for v in ("id", "ood")]
    assert all(stage_status(plan[name], smoke_run, plan) == STALE for name in again)
    assert main(["--plan", "smoke", "--out", str(smoke_run), "--only", "eval", "--dry_run"]) == 0
    stale = [line.split()[-2] for line in capsys.readouterr().out.splitlines() if line.startswith("stale")]
    assert stale == again  # the inputs of the listed evaluations looked up in the whole plan


def test_a_training_killed_before_its_first_checkpoint_starts_again(tmp_path):
    stage = next(s for s in build_stages(PLANS["smoke"]) if s.name == "train/act/z1_scoop")
    (tmp_path / stage.output).mkdir(parents=True)
    assert stage_status(stage, tmp_path) == PENDING
    assert stage_command(stage, tmp_path) == list(stage.command)


def test_a_failing_stage_names_itself_and_its_log_and_records_nothing(tmp_path):
    command = (console_script("egox-collect"), "--embodiment=nobody", "--task=sort", "--root=collect/x/data")
    stage = Stage("collect/bad", "collect", command, (), "0" * 64, "collect/bad-0000000000", 1.0)
    with pytest.raises(CommandError, match=r"(?s)stage collect/bad failed .*log.txt.*invalid choice: 'nobody'"):
        run_stage(stage, tmp_path)
    assert not (tmp_path / stage.directory / "stage.json").exists()


def test_only_runs_the_stages_of_the_kinds_asked_for(tmp_path, monkeypatch, capsys):
    ran = []
    monkeypatch.setattr(experiment, "run_stages", lambda stages, root, **_: ran.extend(stages))
    assert main(["--plan", "smoke", "--out", str(tmp_path), "--only", "collect,merge", "--no_progress"]) == 0
    stages = build_stages(PLANS["smoke"])
    assert ran == [s for s in stages if s.kind in ("collect", "merge")] and ran
    assert main(["--plan", "smoke", "--out", str(tmp_path), "--only", "collect", "--dry_run"]) == 0
    listed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("pending")]
    assert len(listed) == sum(s.kind == "collect" for s in stages)
    with pytest.raises(SystemExit):
        main(["--plan", "smoke", "--out", str(tmp_path), "--only", "training"])
    for flag in ("--dry_run", "--only=eval", "--max_hours=1"):
        with pytest.raises(SystemExit):
            main(["--plan", "smoke", "--out", str(tmp_path), "--report_only", flag])
    assert "--report_only runs nothing: it takes none of --dry_run, --only and --max_hours" in capsys.readouterr().err


def test_fig4_shows_only_the_scoop_targets_and_a_figure_with_nothing_to_draw_is_removed(tmp_path, monkeypatch):
    def row(embodiment, task, method):
        cell = {"embodiment": embodiment, "task": task, "variant": "id", "method": method, "code": [None]}
        return cell | summarize([True, False], [1.0, 0.5])

    rows = [row("z1", "scoop", "mxt_pretrained")]
    rows += [row(e, t, m) for e, t in (("z1", "scoop"), ("g1", "sort")) for m in FIG3_METHODS]
    drawn = {}

    def plot(rows_drawn, methods, path, title):
        drawn[path.name] = {
            (r.get("label") or r["embodiment"], r["method"]) for r in rows_drawn if r["method"] in methods
        }
        return bool(drawn[path.name])

    monkeypatch.setattr(experiment, "collect_rows", lambda stages, root: list(rows))
    monkeypatch.setattr(experiment, "write_results", lambda *args: None)
    monkeypatch.setattr(experiment, "plot_methods", plot)
    plan = PLANS["cpu"]
    experiment.report(plan, [], tmp_path)
    assert drawn["fig4.png"] == {("z1", "mxt_pretrained"), ("z1", "mxt_plus_pretrained")}  # one target: no pooled
    assert ("g1", "act") in drawn["fig3.png"] and (POOLED_LABEL, "act") in drawn["fig3.png"]
    (tmp_path / "fig4.png").write_bytes(b"an earlier run's figure")
    rows[:] = [r for r in rows if r["task"] == "sort"]  # Sort targets only: nothing for Fig. 4
    experiment.report(plan.with_targets((Target("g1", "sort"),)), [], tmp_path)
    assert drawn["fig4.png"] == set() and not (tmp_path / "fig4.png").exists()
