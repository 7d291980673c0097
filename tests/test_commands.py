"""Tests of running the CLIs' subprocesses (lerobot_egox/commands.py)."""

import os
import signal
import subprocess
import sys

import psutil
import pytest

from lerobot_egox.commands import CommandError, run_command


class Stopped(Exception):
    """Raised by the test's SIGTERM handler, as egox-experiment's raises SystemExit."""


def _stop(signum: int, frame: object) -> None:
    raise Stopped


@pytest.fixture
def sigterm_raises():
    previous = signal.signal(signal.SIGTERM, _stop)
    yield
    signal.signal(signal.SIGTERM, previous)


def test_a_sigterm_while_the_tool_starts_still_ends_the_tool(monkeypatch, sigterm_raises):
    """A SIGTERM that lands after the fork but before ``Popen`` returns would leave the tool running, since
    ``subprocess.run`` only kills a child it has finished starting."""
    started: list[psutil.Process] = []

    class SignalledWhileStarting(subprocess.Popen):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            started.append(psutil.Process(self.pid))
            os.kill(os.getpid(), signal.SIGTERM)  # its handler runs here, inside Popen's constructor

    monkeypatch.setattr(subprocess, "Popen", SignalledWhileStarting)
    try:
        with pytest.raises(Stopped):
            run_command([sys.executable, "-c", "import time; time.sleep(120)"])
        (tool,) = started
        assert not tool.is_running()
    finally:
        for tool in started:
            if tool.is_running():
                tool.kill()


def test_a_failing_command_names_its_status_and_the_tail_of_its_log(tmp_path):
    log = tmp_path / "log.txt"
    with pytest.raises(
        CommandError, match=r"python\S* exited with status 3; its output is in .*log.txt, ending:\n.*last"
    ):
        run_command([sys.executable, "-c", "print('last'); raise SystemExit(3)"], log=log)
    assert log.read_text().startswith("$ ")
