"""benchmarks/bench_train.py: samples/s read from lerobot-train's own log lines, the start-up window left out."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

BENCHMARKS = Path(__file__).parents[2] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))  # the script imports its sibling process_memory as a top-level module
_spec = importlib.util.spec_from_file_location("bench_train", BENCHMARKS / "bench_train.py")
bench_train = sys.modules["bench_train"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_train)

BATCH = 32


def lerobot_train_log_line(step: int, update_s: float, data_s: float) -> str:
    """A training log line as lerobot-train 0.6.1 prints it: its meters (names and formats as in
    ``lerobot_train.py``) through LeRobot's own ``MetricsTracker``."""
    meters = {
        "loss": AverageMeter("loss", ":.3f"),
        "grad_norm": AverageMeter("grdn", ":.3f"),
        "lr": AverageMeter("lr", ":0.1e"),
        "update_s": AverageMeter("updt_s", ":.3f"),
        "dataloading_s": AverageMeter("data_s", ":.3f"),
        "samples_per_s": AverageMeter("smp/s", ":.0f"),
    }
    tracker = MetricsTracker(BATCH, num_frames=1000, num_episodes=10, metrics=meters, initial_step=step)
    tracker.loss = 0.25
    tracker.grad_norm = 1.5
    tracker.lr = 1e-4
    tracker.update_s = update_s
    tracker.dataloading_s = data_s
    tracker.samples_per_s = BATCH / (update_s + data_s)
    return f"INFO 2026-12-17 04:00:00 ot_train.py:400 {tracker}"


def test_throughput_is_lerobots_formula_over_the_windows_after_the_first():
    log = "\n".join(
        [
            "INFO lerobot-train starting",
            lerobot_train_log_line(20, update_s=2.5, data_s=1.5),  # start-up: left out
            lerobot_train_log_line(40, update_s=0.15, data_s=0.05),
            lerobot_train_log_line(60, update_s=0.25, data_s=0.15),
        ]
    )
    figures = bench_train.steady_throughput(log, BATCH, windows=2, policy="mxt_plus")
    assert figures["samples_per_s"] == pytest.approx((BATCH / 0.2 + BATCH / 0.4) / 2)
    assert figures["update_s"] == pytest.approx(0.2)
    assert figures["data_s"] == pytest.approx(0.1)
    assert figures["window_samples_per_s"] == pytest.approx([BATCH / 0.2, BATCH / 0.4])


def test_a_log_with_a_window_missing_is_an_error_naming_the_policy():
    log = lerobot_train_log_line(20, update_s=0.2, data_s=0.1)
    with pytest.raises(RuntimeError, match="lerobot-train act_cpu logged 1 windows, not 3"):
        bench_train.steady_throughput(log, BATCH, windows=2, policy="act_cpu")
