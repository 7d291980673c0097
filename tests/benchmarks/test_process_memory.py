"""benchmarks/process_memory.py: peak memory summed over a process and its children."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[2] / "benchmarks"))  # the benchmarks import it as a top-level module
from process_memory import PeakMemory

MIB = 1024**2


def test_peak_memory_counts_the_children_of_the_process():
    """A parent holding little and a child holding 200 MiB: the peak is at least the child's."""
    child_mib = 200
    child = f"b = bytearray({child_mib} * {MIB}); b[::4096] = b'x' * len(b[::4096]); import time; time.sleep(3)"
    parent = textwrap.dedent(
        f"""
        import subprocess, sys
        subprocess.run([sys.executable, "-c", {child!r}], check=True)
        """
    )
    process = subprocess.Popen([sys.executable, "-c", parent])
    memory = PeakMemory(process.pid)
    assert process.wait(timeout=60) == 0
    peak_mib = memory.stop()
    assert child_mib <= peak_mib < child_mib + 200
