"""The teacher thread: the caller's autocast and thread count carried over, the caller's cast cache kept, errors
raised to the caller and a failed caller waiting for its job, a working thread after fork."""

from __future__ import annotations

import multiprocessing
import threading
import time

import pytest
import torch
import torch.nn.functional as F

from lerobot_egox.policies.teacher_thread import awaited_on_error, finished, run_in_background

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


def test_leaves_the_callers_autocast_cast_cache_alone():
    """Within one autocast region a weight is cast once; a job on the thread must not clear that cache."""
    weight, inputs = torch.randn(4, 4, requires_grad=True), torch.randn(2, 4)

    def cast_of(output: torch.Tensor):
        return output.grad_fn.next_functions[1][0].next_functions[0][0]  # mm <- t <- the cast of the weight

    with torch.autocast("cpu", dtype=torch.bfloat16):
        first = F.linear(inputs, weight)
        run_in_background(lambda: F.linear(inputs, inputs), "cpu").result(RESULT_TIMEOUT_S)
        second = F.linear(inputs, weight)
    assert cast_of(first) is cast_of(second)


def test_runs_with_the_callers_torch_thread_count():
    before = torch.get_num_threads()
    try:
        for count in (1, 2, 1):
            torch.set_num_threads(count)
            assert run_in_background(torch.get_num_threads, "cpu").result(RESULT_TIMEOUT_S) == count
            assert torch.get_num_threads() == count
    finally:
        torch.set_num_threads(before)


def test_a_failing_caller_waits_for_its_job():
    done = []

    def slow() -> None:
        time.sleep(0.5)
        done.append(True)

    job = run_in_background(slow, "cpu")
    with pytest.raises(ValueError, match="student failed"), awaited_on_error(job):
        raise ValueError("student failed")
    assert done == [True]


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
