"""Peak memory of a benchmarked command: the largest proportional set size (PSS, shared pages split between the
processes that map them) summed over the process and its descendants (DataLoader workers, async envs), sampled in a
thread while it runs. Shared by the benchmark scripts of this folder."""

from __future__ import annotations

import threading

import psutil

MEMORY_POLL_S = 0.5


class PeakMemory:
    """Samples the summed PSS of ``pid``'s process tree every ``MEMORY_POLL_S`` until :meth:`stop`."""

    def __init__(self, pid: int) -> None:
        self.peak_bytes = 0
        self._root = psutil.Process(pid)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._done.wait(MEMORY_POLL_S):
            total = 0
            try:
                processes = [self._root, *self._root.children(recursive=True)]
            except psutil.NoSuchProcess:
                return
            for process in processes:
                try:
                    total += process.memory_full_info().pss
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    continue
            self.peak_bytes = max(self.peak_bytes, total)

    def stop(self) -> float:
        """Stop sampling; the peak in MB."""
        self._done.set()
        self._thread.join()
        return self.peak_bytes / 2**20
