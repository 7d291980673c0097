"""One background thread on which MXT+'s EMA teachers compute the dreaming targets of a training step while the
student's tokenizers and trunk run on the calling thread.

The teachers need no gradient, and the student's forward neither reads what they write (the dreaming centres) nor
writes what they read; PyTorch releases the GIL inside its kernels. On a small CPU machine trained with one torch
thread per process (as ``lerobot-train`` should be there, docs/mxt_plus.md "Workers and threads"), the training
step leaves the other core to the DataLoader workers part of the time, and the teacher's image encodings fill it.
The result is the same computation as inline: only where it runs changes.

The thread is created on first use and dropped in a forked child (whose copy of it would never run). Each job runs
under the caller's autocast state and torch thread count, which PyTorch keeps per thread. The autocast state is set
directly rather than by entering ``torch.autocast``: leaving that context on the thread would clear the
process-wide cast cache under the caller's forward.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor, wait
from contextlib import contextmanager

import torch

_executor: ThreadPoolExecutor | None = None


def _forget_executor() -> None:
    global _executor
    _executor = None


os.register_at_fork(after_in_child=_forget_executor)


def run_in_background[T](fn: Callable[[], T], device_type: str) -> Future[T]:
    """Run ``fn`` on the teacher thread under the calling thread's autocast state for ``device_type`` and its torch
    thread count."""
    global _executor
    if _executor is None:
        _executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="egox-teacher")
    enabled = torch.is_autocast_enabled(device_type)
    dtype = torch.get_autocast_dtype(device_type)
    threads = torch.get_num_threads()

    def as_the_caller() -> T:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        was_enabled, was_dtype = torch.is_autocast_enabled(device_type), torch.get_autocast_dtype(device_type)
        torch.set_autocast_enabled(device_type, enabled)
        torch.set_autocast_dtype(device_type, dtype)
        try:
            return fn()
        finally:
            torch.set_autocast_enabled(device_type, was_enabled)
            torch.set_autocast_dtype(device_type, was_dtype)

    return _executor.submit(as_the_caller)


def finished[T](value: T) -> Future[T]:
    """A future already holding ``value``: the inline counterpart of :func:`run_in_background`."""
    future: Future[T] = Future()
    future.set_result(value)
    return future


@contextmanager
def awaited_on_error(future: Future) -> Iterator[None]:
    """Wait for ``future`` when the block raises, so that no background job outlives the call that failed."""
    try:
        yield
    except BaseException:
        wait([future])
        raise
