"""One background thread on which MXT+'s EMA teachers compute the dreaming targets of a training step while the
student's tokenizers and trunk run on the calling thread.

The teachers need no gradient and read nothing the student's forward writes, so the two can run at once; PyTorch
releases the GIL inside its kernels. On a small CPU machine trained with one torch thread per process (as
``lerobot-train`` should be there, docs/mxt_plus.md "Workers and threads"), the training step leaves the other
core to the DataLoader workers part of the time, and the teacher's image encodings fill it. The result is the
same computation as inline: only where it runs changes.

The thread is created on first use and dropped in a forked child (whose copy of it would never run), and the
caller's autocast state, which PyTorch keeps per thread, is carried over.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import torch

_executor: ThreadPoolExecutor | None = None


def _forget_executor() -> None:
    global _executor
    _executor = None


os.register_at_fork(after_in_child=_forget_executor)


def run_in_background[T](fn: Callable[[], T], device_type: str) -> Future[T]:
    """Run ``fn`` on the teacher thread under the calling thread's autocast state for ``device_type``."""
    global _executor
    if _executor is None:
        _executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="egox-teacher")
    enabled = torch.is_autocast_enabled(device_type)
    dtype = torch.get_autocast_dtype(device_type)

    def under_callers_autocast() -> T:
        with torch.autocast(device_type, dtype=dtype, enabled=enabled):
            return fn()

    return _executor.submit(under_callers_autocast)


def finished[T](value: T) -> Future[T]:
    """A future already holding ``value``: the inline counterpart of :func:`run_in_background`."""
    future: Future[T] = Future()
    future.set_result(value)
    return future
