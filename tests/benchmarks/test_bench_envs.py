"""benchmarks/bench_envs.py: the comparison of two expert tables."""

from __future__ import annotations

import copy
import importlib.util
import sys
from pathlib import Path

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "bench_envs.py"
_spec = importlib.util.spec_from_file_location("bench_envs", SCRIPT)
bench_envs = sys.modules["bench_envs"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_envs)

ROW = {"success": 49, "episodes": 50, "mean_score": 0.99, "mean_steps": 300.0, "failed_seeds": [7]}


def test_identical_tables_have_no_differences():
    table = {"experts": {"z1/scoop/id": ROW, "z1/sort/id": {**ROW, "failed_seeds": []}}}
    assert bench_envs.expert_differences(table, copy.deepcopy(table)) == []


def test_a_changed_seed_score_or_missing_row_is_reported():
    before = {"experts": {"z1/scoop/id": ROW, "z1/sort/id": ROW, "g1/sort/id": ROW}}
    after = copy.deepcopy(before)
    after["experts"]["z1/scoop/id"]["failed_seeds"] = [8]  # same success count, another seed failed
    after["experts"]["z1/sort/id"]["mean_score"] = 0.9901
    del after["experts"]["g1/sort/id"]
    lines = bench_envs.expert_differences(before, after)
    assert len(lines) == 3
    assert lines[0] == "g1/sort/id: only in the first"
    assert "failed seeds [7] -> [8]" in lines[1] and lines[1].startswith("z1/scoop/id: 49/50")
    assert "score 0.99000" in lines[2] and "score 0.99010" in lines[2]
