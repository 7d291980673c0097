"""egox-report on lerobot-eval outputs (eval_info.json as lerobot-eval writes it) and egox-experiment results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from matplotlib import image

from lerobot_egox.experiment.results import SCORE_RANGE, mean_interval, wilson_interval
from lerobot_egox.scripts.report import main

ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}


def egox_report_command(*args: str | Path) -> subprocess.CompletedProcess:
    """``egox-report`` as a command (``python -m``: the console script appears once the package is reinstalled)."""
    command = [sys.executable, "-m", "lerobot_egox.scripts.report", *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV)


def egox_report(capsys: pytest.CaptureFixture, *args: str | Path) -> tuple[int, str]:
    """``egox-report`` in this process: its exit status and what it wrote to stderr."""
    status = main([str(arg) for arg in args])
    return status, capsys.readouterr().err


def write_eval(folder: Path, task_group: str, successes: list[bool], sum_rewards: list[float]) -> Path:
    """An eval_info.json laid out as lerobot-eval's eval_policy_all writes it (per_task, per_group, overall)."""
    folder.mkdir(parents=True)
    metrics = {
        "sum_rewards": sum_rewards,
        "max_rewards": [min(r, 0.25) for r in sum_rewards],  # the largest one-step score increase
        "successes": successes,
        "video_paths": [],
        "predicted_video_paths": [],
    }
    aggregate = {"avg_sum_reward": sum(sum_rewards) / len(sum_rewards), "n_episodes": len(successes)}
    info = {
        "per_task": [{"task_group": task_group, "task_id": 0, "metrics": metrics}],
        "per_group": {task_group: aggregate},
        "overall": aggregate,
    }
    (folder / "eval_info.json").write_text(json.dumps(info))
    return folder


def experiment_row(method: str, variant: str, success_rate: float, score: float) -> dict:
    return {
        "embodiment": "xarm7",
        "task": "sort",
        "variant": variant,
        "method": method,
        "success_rate": success_rate,
        "ci95": [0.0, 1.0],
        "score": score,
        "score_ci95": [0.0, 1.0],
        "n_episodes": 10,
        "seed": 100_000,
        "checkpoint": "act/checkpoints/last/pretrained_model",
    }


def write_experiment(folder: Path, rows: list[dict]) -> Path:
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps(rows))
    return folder


def test_report_of_an_eval_and_an_experiment(tmp_path: Path):
    scores = [1.0, 0.25, 1.0, 0.5]
    evaluation = write_eval(tmp_path / "eval_z1", "z1_scoop_ood", [True, False, True, False], scores)
    experiment = write_experiment(tmp_path / "exp", [experiment_row("act", "id", 0.3, 0.55)])
    out = tmp_path / "report"
    result = egox_report_command(evaluation, experiment, "--out", out, "--seed", "7")
    assert result.returncode == 0, result.stderr[-3000:]

    rows = json.loads((out / "report.json").read_text())
    assert [row["run"] for row in rows] == ["eval_z1", "act"]
    first = rows[0]
    assert (first["embodiment"], first["task"], first["variant"]) == ("z1", "scoop", "ood")
    assert first["success_rate"] == 0.5 and first["ci95"] == pytest.approx(wilson_interval(2, 4))
    assert first["score"] == pytest.approx(0.6875)  # the mean final score, sum_rewards; not max_rewards
    assert first["score_ci95"] == pytest.approx(mean_interval(scores, bounds=SCORE_RANGE))  # cut at a score of 1
    assert first["n_episodes"] == 4 and first["episode_seeds"] == [7, 8, 9, 10]
    assert rows[1]["method"] == "act" and rows[1]["score"] == 0.55 and rows[1]["source"] == str(experiment)

    low, high = wilson_interval(2, 4)
    table = (out / "report.md").read_text()
    assert f"| eval_z1 | z1 | scoop | ood | 50 ({100 * low:.0f}-{100 * high:.0f}) | 0.688 (" in table
    assert "| act | xarm7 | sort | id | 30 (0-100) | 0.550 (0.000-1.000) | 10 |" in table
    assert table in result.stdout
    height, width, _ = image.imread(out / "report.png").shape
    assert height > 100 and width > 100


def test_runs_of_several_experiments_are_told_apart(tmp_path: Path, capsys: pytest.CaptureFixture):
    first = write_experiment(tmp_path / "cpu_a", [experiment_row("act", "id", 0.3, 0.5)])
    second = write_experiment(tmp_path / "cpu_b", [experiment_row("act", "id", 0.6, 0.7)])
    assert egox_report(capsys, first, second, "--out", tmp_path / "report") == (0, "")
    rows = json.loads((tmp_path / "report" / "report.json").read_text())
    assert [row["run"] for row in rows] == ["cpu_a/act", "cpu_b/act"]


def test_evals_in_folders_of_one_name_are_told_apart_by_their_parents(tmp_path: Path, capsys: pytest.CaptureFixture):
    """egox-experiment writes every lerobot-eval output to ``eval/<cell>-<key>/eval``: each keeps its own bars."""
    first = write_eval(tmp_path / "eval" / "act_z1-1a" / "eval", "z1_scoop_id", [True, False], [1.0, 0.5])
    second = write_eval(tmp_path / "eval" / "mxt_z1-2b" / "eval", "z1_scoop_id", [True, True], [1.0, 1.0])
    assert egox_report(capsys, first, second, "--out", tmp_path / "report") == (0, "")
    rows = json.loads((tmp_path / "report" / "report.json").read_text())
    assert [(row["run"], row["success_rate"]) for row in rows] == [("act_z1-1a/eval", 0.5), ("mxt_z1-2b/eval", 1.0)]
    status, stderr = egox_report(capsys, first, first, "--out", tmp_path / "report_twice")
    assert status == 1 and f"{first}: given more than once" in stderr


def test_an_eval_without_an_egox_task_group_names_the_file_and_field(tmp_path: Path, capsys: pytest.CaptureFixture):
    evaluation = write_eval(tmp_path / "old_eval", "egox", [True], [1.0])
    status, stderr = egox_report(capsys, evaluation, "--out", tmp_path / "report")
    assert status == 1
    assert f"{evaluation / 'eval_info.json'}: field per_task[*].task_group: task group 'egox'" in stderr
    assert "re-run lerobot-eval --env.type=egox" in stderr
    assert not (tmp_path / "report").exists()


def test_an_experiment_row_without_a_score_names_the_file_and_row(tmp_path: Path, capsys: pytest.CaptureFixture):
    row = experiment_row("act", "id", 0.3, 0.5)
    del row["score"]
    experiment = write_experiment(tmp_path / "exp", [experiment_row("act", "ood", 0.1, 0.2), row])
    status, stderr = egox_report(capsys, experiment, "--out", tmp_path / "report")
    assert status == 1 and f"{experiment / 'results.json'}: row 1 has no field score" in stderr


def test_a_non_finite_score_names_the_file_episode_and_field(tmp_path: Path, capsys: pytest.CaptureFixture):
    evaluation = write_eval(tmp_path / "eval", "g1_sort_id", [False, False], [0.5, float("nan")])
    status, stderr = egox_report(capsys, evaluation, "--out", tmp_path / "report")
    assert status == 1 and f"{evaluation / 'eval_info.json'}: episode 1, field sum_rewards" in stderr


def test_a_folder_that_is_neither_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture):
    status, stderr = egox_report(capsys, tmp_path / "nothing", "--out", tmp_path / "report")
    assert status == 1 and f"{tmp_path / 'nothing'}: has neither eval_info.json" in stderr


def test_an_unreadable_eval_info_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture):
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "eval_info.json").write_text('{"per_task": [')
    status, stderr = egox_report(capsys, tmp_path / "eval", "--out", tmp_path / "report")
    assert status == 1 and f"{tmp_path / 'eval' / 'eval_info.json'}: not valid JSON" in stderr
