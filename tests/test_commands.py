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


SLEEPING_TOOL = [sys.executable, "-c", "import time; time.sleep(120)"]


@pytest.fixture
def started_tools():
    """The tools a test starts; any still running at its end is killed."""
    started: list[psutil.Process] = []
    yield started
    for tool in started:
        if tool.is_running():
            tool.kill()


def _assert_stopped_with_the_tool_ended(started: list[psutil.Process]) -> None:
    with pytest.raises(Stopped):
        run_command(SLEEPING_TOOL)
    (tool,) = started
    assert not tool.is_running()


def test_a_sigterm_while_the_tool_starts_still_ends_the_tool(monkeypatch, sigterm_raises, started_tools):
    """A SIGTERM that lands after the fork but before ``Popen`` returns would leave the tool running, since
    ``subprocess.run`` only kills a child it has finished starting."""

    class SignalledWhileStarting(subprocess.Popen):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            started_tools.append(psutil.Process(self.pid))
            os.kill(os.getpid(), signal.SIGTERM)  # its handler runs here, inside Popen's constructor

    monkeypatch.setattr(subprocess, "Popen", SignalledWhileStarting)
    _assert_stopped_with_the_tool_ended(started_tools)


def test_a_sigterm_as_the_handler_is_put_back_still_ends_the_tool(monkeypatch, sigterm_raises, started_tools):
    """The last moment of the hold: a SIGTERM right after the real handler is back must find the tool guarded."""
    real_signal = signal.signal

    class RecordingPopen(subprocess.Popen):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            started_tools.append(psutil.Process(self.pid))

    def signal_then_sigterm(signum, handler):
        previous = real_signal(signum, handler)
        if signum == signal.SIGTERM and handler is _stop and started_tools:
            os.kill(os.getpid(), signal.SIGTERM)
        return previous

    monkeypatch.setattr(subprocess, "Popen", RecordingPopen)
    monkeypatch.setattr(signal, "signal", signal_then_sigterm)
    _assert_stopped_with_the_tool_ended(started_tools)


def test_a_sigterm_held_while_the_tool_fails_to_start_is_not_lost(monkeypatch, sigterm_raises):
    class SignalledThenFailing(subprocess.Popen):
        def __init__(self, *args, **kwargs):
            os.kill(os.getpid(), signal.SIGTERM)
            raise FileNotFoundError("no such tool")

    monkeypatch.setattr(subprocess, "Popen", SignalledThenFailing)
    with pytest.raises(Stopped):
        run_command(["no-such-tool"])


def test_a_failing_command_names_its_status_and_the_tail_of_its_log(tmp_path):
    log = tmp_path / "log.txt"
    with pytest.raises(
        CommandError, match=r"python\S* exited with status 3; its output is in .*log.txt, ending:\n.*last"
    ):
        run_command([sys.executable, "-c", "print('last'); raise SystemExit(3)"], log=log)
    assert log.read_text().startswith("$ ")
