"""benchmarks/bench_dreaming.py: the copy-the-present baseline of the dreaming loss."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parents[1] / "policies"))
from mxt_testing import build_policy, training_batches

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "bench_dreaming.py"
_spec = importlib.util.spec_from_file_location("bench_dreaming", SCRIPT)
bench_dreaming = sys.modules["bench_dreaming"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_dreaming)


def test_copying_the_present_costs_nothing_only_where_the_future_is_the_present(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset).eval()
    batch = next(training_batches(policy, two_embodiment_dataset, 8))
    with torch.no_grad():
        moving = bench_dreaming.copy_loss(policy, batch)
        standing = bench_dreaming.copy_loss(policy, bench_dreaming.present_only(batch))
    assert standing < 1e-5  # the present is the future: copying it is exact
    assert moving > 100 * max(standing, 1e-6)  # the scene moves between the frames: copying it is not
