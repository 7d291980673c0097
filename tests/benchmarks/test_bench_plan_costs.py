"""benchmarks/bench_plan_costs.py: the measured costs it reads from stage records."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from lerobot_egox.experiment.plans import PLANS, PROCESS_START_S
from lerobot_egox.experiment.stages import build_stages

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "bench_plan_costs.py"
_spec = importlib.util.spec_from_file_location("bench_plan_costs", SCRIPT)
bench_plan_costs = sys.modules["bench_plan_costs"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_plan_costs)

STAGES = {stage.name: stage for stage in build_stages(PLANS["cpu"])}
ACT = STAGES["train/act/z1_scoop"]  # 3,000 steps


@pytest.mark.parametrize(
    ("record", "step_s"),
    [
        ({"seconds": PROCESS_START_S + 3000.0, "attempts": [{}]}, 1.0),  # one run of every step
        ({"seconds": PROCESS_START_S + 1000.0, "attempts": [{}, {}], "resumed_from_step": 2000}, 1.0),
        ({"seconds": PROCESS_START_S + 3000.0, "attempts": [{}, {}], "resumed_from_step": None}, 1.0),
        ({"seconds": PROCESS_START_S + 1000.0, "attempts": [{}, {}]}, None),  # resumed, from an unknown step
    ],
)
def test_train_seconds_per_step_count_only_the_last_runs_steps(record, step_s):
    assert bench_plan_costs.train_step_s(ACT, record) == step_s


def test_an_evaluation_counts_only_when_every_episode_ran_its_full_length(tmp_path):
    stage = STAGES["eval/act/z1_scoop/id"]
    info = tmp_path / stage.output / "eval_info.json"
    info.parent.mkdir(parents=True)
    record = {"seconds": PROCESS_START_S + 100.0}
    info.write_text(json.dumps({"per_task": [{"metrics": {"successes": [False] * 10}}]}))
    full = 10 * PLANS["cpu"].episode_steps("scoop", evaluation=True)
    assert bench_plan_costs.full_length_eval_rate(stage, record, tmp_path, PLANS["cpu"]) == full / 100.0
    info.write_text(json.dumps({"per_task": [{"metrics": {"successes": [True] + [False] * 9}}]}))
    assert bench_plan_costs.full_length_eval_rate(stage, record, tmp_path, PLANS["cpu"]) is None


def test_a_collection_rate_is_kept_frames_over_the_run_less_start_up(tmp_path):
    stage = STAGES["collect/z1_scoop_50"]
    meta = tmp_path / stage.output / "meta"
    meta.mkdir(parents=True)
    (meta / "info.json").write_text(json.dumps({"total_frames": 5000}))
    assert bench_plan_costs.collect_rate(stage, {"seconds": PROCESS_START_S + 250.0}, tmp_path) == 20.0
