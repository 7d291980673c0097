"""benchmarks/bench_frame_cache.py: both settings timed on the same items, the warm one from a full cache."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).parents[2] / "benchmarks"
_spec = importlib.util.spec_from_file_location("bench_frame_cache", BENCHMARKS / "bench_frame_cache.py")
bench_frame_cache = sys.modules["bench_frame_cache"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_frame_cache)


def test_a_small_run_times_both_settings_and_leaves_the_budget_as_it_was(
    two_embodiment_dataset: Path, tmp_path: Path, capsys
):
    from lerobot_egox.decoded_frame_cache import process_cache

    cache = process_cache()
    budget = cache.budget_bytes
    cache.clear()
    out = tmp_path / "out.json"
    bench_frame_cache.main(
        ["--dataset", str(two_embodiment_dataset), "--rounds", "2", "--items", "5", "--json", str(out)]
    )
    results = json.loads(out.read_text())
    assert results["items"] == 120 and results["cached_frames"] == 120  # every frame of the dataset, once
    assert all(len(results["ms_per_item_rounds"][setting]) == 2 for setting in ("off", "warm"))
    assert all(value > 0 for value in results["ms_per_item"].values())
    assert cache.budget_bytes == budget
    assert "cache warm" in capsys.readouterr().out
    cache.clear()


def test_the_memory_run_keeps_every_frame_in_slabs():
    memory = bench_frame_cache.bench_memory(100)
    assert memory["frames"] == 100
    assert memory["frame_mib"] == 100 * 3 * 96 * 96 / 2**20
    assert memory["frame_mib"] <= memory["slab_mib"] <= memory["frame_mib"] + 8
