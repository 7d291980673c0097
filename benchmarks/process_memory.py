"""Peak memory of a benchmarked command: the largest proportional set size (PSS, shared pages split between the
processes that map them) summed over the process and its descendants (DataLoader workers, async envs), sampled in a
thread while it runs from each process's ``/proc/<pid>/smaps_rollup`` (Linux). Shared by the benchmark scripts of
this folder."""

from __future__ import annotations

import threading
from pathlib import Path

import psutil

MEMORY_POLL_S = 0.5
KIB = 1024


def pss_bytes(pid: int) -> int:
    """The proportional set size of process ``pid`` from ``/proc/<pid>/smaps_rollup``."""
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if line.startswith("Pss:"):
            return int(line.split()[1]) * KIB
    raise RuntimeError(f"/proc/{pid}/smaps_rollup has no Pss line")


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
                    total += pss_bytes(process.pid)
                except (FileNotFoundError, ProcessLookupError, PermissionError):
                    continue  # the process ended between listing and reading
            self.peak_bytes = max(self.peak_bytes, total)

    def stop(self) -> float:
        """Stop sampling; the peak in MiB."""
        self._done.set()
        self._thread.join()
        return self.peak_bytes / KIB**2
