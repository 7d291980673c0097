"""Keeping the process's CPU scheduling policy through the AV1 encoder.

LeRobot encodes episode videos with PyAV's ``libsvtav1``. Run as root, the SVT-AV1 encoder switches the thread
that drives it to the real-time ``SCHED_FIFO`` policy and leaves it there (measured with PyAV 15 and SVT-AV1 on
Linux: ``os.sched_getscheduler(0)`` is 0 before the first encoded frame and 1 after, also after the container is
closed). A real-time thread pre-empts everything else on its cores, and every process it starts inherits the policy:
an ``egox-collect`` or ``egox-demo`` run as root would then run its ``lerobot-train`` and ``lerobot-eval`` children
in real time, starving the rest of the machine. :func:`keep_scheduling_policy` restores the policy and priority the
thread had before. As a regular user the encoder cannot raise the policy and this changes nothing.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

CALLING_THREAD = 0


@contextmanager
def keep_scheduling_policy() -> Iterator[None]:
    """Run the body, then give the calling thread back the scheduling policy and priority it had before."""
    policy, param = os.sched_getscheduler(CALLING_THREAD), os.sched_getparam(CALLING_THREAD)
    try:
        yield
    finally:
        if (os.sched_getscheduler(CALLING_THREAD), os.sched_getparam(CALLING_THREAD)) != (policy, param):
            os.sched_setscheduler(CALLING_THREAD, policy, param)
