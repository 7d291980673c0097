"""The teacher thread: the caller's autocast carried over, errors raised to the caller, a working thread after fork."""

from __future__ import annotations

import multiprocessing
import threading

import pytest
import torch

from lerobot_egox.policies.teacher_thread import finished, run_in_background

RESULT_TIMEOUT_S = 30


def _autocast_seen() -> tuple[bool, torch.dtype, str]:
    return torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"), threading.current_thread().name


def test_runs_on_its_own_thread_under_the_callers_autocast():
    with torch.autocast("cpu", dtype=torch.bfloat16):
        enabled, dtype, name = run_in_background(_autocast_seen, "cpu").result(RESULT_TIMEOUT_S)
    assert (enabled, dtype) == (True, torch.bfloat16)
    assert name.startswith("egox-teacher") and name != threading.current_thread().name
    enabled, _, _ = run_in_background(_autocast_seen, "cpu").result(RESULT_TIMEOUT_S)
    assert not enabled


def test_an_error_reaches_the_caller():
    def fail() -> None:
        raise ValueError("bad frame")

    with pytest.raises(ValueError, match="bad frame"):
        run_in_background(fail, "cpu").result(RESULT_TIMEOUT_S)


def test_finished_holds_its_value():
    assert finished(3).result(0) == 3


def _use_after_fork() -> None:
    assert run_in_background(lambda: 7, "cpu").result(RESULT_TIMEOUT_S) == 7


def test_a_forked_child_gets_a_thread_of_its_own():
    run_in_background(lambda: None, "cpu").result(RESULT_TIMEOUT_S)  # the parent's thread exists
    child = multiprocessing.get_context("fork").Process(target=_use_after_fork)
    child.start()
    child.join(2 * RESULT_TIMEOUT_S)
    if child.is_alive():
        child.kill()
    assert child.exitcode == 0
