import dataclasses
import json
import shutil
import signal
import subprocess
import sys
import time

import psutil
import pytest

from lerobot_egox.experiment import runner
from lerobot_egox.experiment.provenance import code_fingerprint
from lerobot_egox.experiment.runner import (
    DONE,
    PENDING,
    RESUMABLE,
    STALE,
    RunFolderBusy,
    describe,
    run_folder_lock,
    run_stages,
    stage_status,
)
from lerobot_egox.experiment.stages import Stage

HOUR_S = 3600.0


def python_stage(name: str, key: str) -> Stage:
    """A stage whose command writes its output file (the runner does not care which tool a stage runs)."""
    directory = f"eval/{name}-{key[:10]}"
    code = f"import pathlib; pathlib.Path('{directory}/eval').mkdir(); pathlib.Path('{directory}/eval/x').touch()"
    return Stage(f"eval/{name}", "eval", (sys.executable, "-c", code), (), key * 64, directory, HOUR_S)


def test_max_hours_stops_before_a_stage_that_would_not_fit_and_the_next_call_goes_on(tmp_path):
    first, second = python_stage("first", "a"), python_stage("second", "b")
    assert run_stages([first, second], tmp_path, max_hours=0.9, progress=False) == [first]  # the first always runs
    assert (stage_status(first, tmp_path), stage_status(second, tmp_path)) == (DONE, PENDING)
    assert "2 stages, 1 done; estimated time for the rest on this machine: 1h00m" in describe([first, second], tmp_path)
    assert run_stages([first, second], tmp_path, max_hours=0.1, progress=False) == [second]  # one stage always runs
    record = json.loads((tmp_path / second.directory / "stage.json").read_text())
    assert record["key"] == second.key and record["inputs"] == [] and record["resumed_from_step"] is None
    assert [record["name"] for record in runner.stage_records([second, first], tmp_path)] == [
        "eval/second",
        "eval/first",
    ]


def test_a_record_with_another_key_is_not_done(tmp_path):
    stage = python_stage("first", "a")
    run_stages([stage], tmp_path, progress=False)
    record = tmp_path / stage.directory / "stage.json"
    record.write_text(json.dumps({**json.loads(record.read_text()), "key": "f" * 64}))
    assert stage_status(stage, tmp_path) == PENDING
    assert run_stages([stage], tmp_path, progress=False) == [stage]  # the folder is emptied and the stage runs again


def test_a_stage_runs_with_its_environment_variables(tmp_path):
    directory = "train/threads-cccccccccc"
    code = f"import os, pathlib; pathlib.Path('{directory}/train').mkdir(); print(os.environ['OMP_NUM_THREADS'])"
    stage = Stage("train/threads", "train", (sys.executable, "-c", code), (), "c" * 64, directory, 1.0, {}, {})
    threaded = dataclasses.replace(stage, env={"OMP_NUM_THREADS": "7"})
    run_stages([threaded], tmp_path, progress=False)
    assert (tmp_path / directory / "log.txt").read_text().splitlines()[-1] == "7"
    assert json.loads((tmp_path / directory / "stage.json").read_text())["env"] == {"OMP_NUM_THREADS": "7"}


def test_a_stage_waits_until_its_inputs_are_done(tmp_path, capsys):
    training = python_stage("training", "d")
    evaluation = dataclasses.replace(python_stage("evaluation", "e"), inputs=(training.name,))
    plan = [training, evaluation]
    assert run_stages([evaluation], tmp_path, progress=False, plan_stages=plan) == []  # as with --only eval
    assert f"skipped {evaluation.name}: its inputs {training.name} are not done" in capsys.readouterr().out
    assert stage_status(evaluation, tmp_path) == PENDING
    assert run_stages(plan, tmp_path, progress=False) == plan


def test_stages_made_from_an_input_that_was_made_again_are_stale_and_made_again(tmp_path):
    """Deleting a stage folder makes that stage again (docs/experiments.md); what was made from it, directly or
    further down, is then stale until it is made again from the new one."""
    data = python_stage("data", "d")
    training = dataclasses.replace(python_stage("training", "e"), inputs=(data.name,))
    evaluation = dataclasses.replace(python_stage("evaluation", "f"), inputs=(training.name,))
    plan = [data, training, evaluation]
    by_name = {stage.name: stage for stage in plan}
    assert run_stages(plan, tmp_path, progress=False) == plan
    assert [stage_status(s, tmp_path, by_name) for s in plan] == [DONE, DONE, DONE]
    shutil.rmtree(tmp_path / data.directory)
    assert [stage_status(s, tmp_path, by_name) for s in plan] == [PENDING, STALE, STALE]
    assert stage_status(evaluation, tmp_path) == DONE  # without the plan, a stage's own record alone
    assert "3 stages, 0 done" in describe(plan, tmp_path) and "stale " in describe(plan, tmp_path)
    assert run_stages(plan, tmp_path, progress=False) == plan  # the data, then everything made from it
    assert [stage_status(s, tmp_path, by_name) for s in plan] == [DONE, DONE, DONE]
    assert run_stages(plan, tmp_path, progress=False) == []
    path = tmp_path / training.directory / "stage.json"
    trained = json.loads(path.read_text())
    path.write_text(json.dumps({**trained, "finished": "2999-01-01T00:00:00+00:00"}))
    assert stage_status(evaluation, tmp_path, by_name) == DONE  # a clock's reading alone changes nothing
    path.write_text(json.dumps({**trained, "made": "another making"}))
    # made again from the new training, in an emptied folder (its command's mkdir would fail in the old one)
    assert run_stages(plan, tmp_path, progress=False) == [evaluation]
    # records from before the making ids: an input that finished after the stage was made again
    evaluated_path = tmp_path / evaluation.directory / "stage.json"
    evaluated = {k: v for k, v in json.loads(evaluated_path.read_text()).items() if k != "made_from"}
    evaluated_path.write_text(json.dumps(evaluated))
    old_trained = {k: v for k, v in json.loads(path.read_text()).items() if k != "made"}
    path.write_text(json.dumps({**old_trained, "finished": evaluated["finished"]}))
    assert stage_status(evaluation, tmp_path, by_name) == DONE
    path.write_text(json.dumps({**old_trained, "finished": "2999-01-01T00:00:00+00:00"}))
    assert stage_status(evaluation, tmp_path, by_name) == STALE


def test_an_interrupted_training_of_inputs_made_again_since_starts_over(tmp_path):
    """A checkpoint trained on data that was made again since is not resumed: the training starts from scratch."""
    data = python_stage("data", "d")
    directory = "train/cut-cccccccccc"
    finish = (
        f"import pathlib; pathlib.Path('{directory}/train').mkdir(); pathlib.Path('{directory}/train/finished').touch()"
    )
    training = Stage("train/cut", "train", (sys.executable, "-c", finish), (data.name,), "c" * 64, directory, 1.0)
    plan = {stage.name: stage for stage in (data, training)}
    run_stages([data], tmp_path, progress=False)
    checkpoint = tmp_path / training.output / "checkpoints" / "last" / "pretrained_model"
    checkpoint.mkdir(parents=True)
    (checkpoint / "train_config.json").write_text("{}")
    attempts = {"codes": [code_fingerprint()], "made_from": runner.inputs_made(training, tmp_path, plan)}
    (tmp_path / directory / "attempts.json").write_text(json.dumps(attempts))  # killed after its first checkpoint
    assert stage_status(training, tmp_path, plan) == RESUMABLE
    shutil.rmtree(tmp_path / data.directory)
    run_stages([data], tmp_path, progress=False)  # the data made again
    assert stage_status(training, tmp_path, plan) == PENDING
    assert run_stages([data, training], tmp_path, progress=False) == [training]
    assert not checkpoint.exists() and (tmp_path / directory / "train" / "finished").is_file()


def test_a_resumable_training_is_charged_the_steps_it_has_left(tmp_path):
    directory = "train/half-cccccccccc"
    stage = Stage("train/half", "train", ("lerobot-train",), (), "c" * 64, directory, 2 * HOUR_S, {"steps": 3000})
    checkpoints = tmp_path / stage.output / "checkpoints"
    (checkpoints / "001500" / "pretrained_model").mkdir(parents=True)
    (checkpoints / "001500" / "pretrained_model" / "train_config.json").write_text("{}")
    (checkpoints / "001500" / "training_state").mkdir()
    (checkpoints / "001500" / "training_state" / "training_step.json").write_text(json.dumps({"step": 1500}))
    (checkpoints / "last").symlink_to("001500")
    assert stage_status(stage, tmp_path) == RESUMABLE
    assert runner.remaining_estimate_s(stage, tmp_path) == pytest.approx(HOUR_S)
    listing = describe([stage], tmp_path)
    assert "resumable   1h00m  train/half" in listing and "for the rest on this machine: 1h00m" in listing


def test_a_resumed_training_records_the_code_of_every_attempt(tmp_path, monkeypatch):
    directory = "train/resumed-cccccccccc"
    finish = f"import pathlib; pathlib.Path('{directory}/train/finished').touch()"
    stage = Stage("train/resumed", "train", (sys.executable, "-c", finish), (), "c" * 64, directory, 1.0)
    checkpoint = tmp_path / stage.output / "checkpoints" / "last" / "pretrained_model"
    checkpoint.mkdir(parents=True)
    (checkpoint / "train_config.json").write_text("{}")  # an interrupted training, by code that recorded nothing
    (checkpoint.parent / "training_state").mkdir()
    (checkpoint.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": 2000}))
    assert stage_status(stage, tmp_path) == RESUMABLE
    monkeypatch.setattr(runner, "lerobot_resume_command", lambda output: [sys.executable, "-c", finish])
    assert run_stages([stage], tmp_path, progress=False) == [stage]
    record = json.loads((tmp_path / directory / "stage.json").read_text())
    assert record["attempts"] == [None, code_fingerprint()] and record["code"] == code_fingerprint()
    assert record["resumed_from_step"] == 2000, "the record's seconds are of the resumed run only: say from where"
    assert (checkpoint / "train_config.json").is_file()  # resumed in place, not emptied


def test_one_process_at_a_time_runs_the_stages_of_a_folder(tmp_path):
    busy = pytest.raises(
        RunFolderBusy, match=f"another egox-experiment, or a tool one started, is running in {tmp_path}"
    )
    with run_folder_lock(tmp_path), busy, run_folder_lock(tmp_path):
        pass
    with run_folder_lock(tmp_path):  # released when the first run ends
        pass


def test_a_record_names_the_code_that_made_it_and_stages_of_other_code_are_noted(tmp_path, capsys):
    stage = python_stage("first", "a")
    run_stages([stage], tmp_path, progress=False)
    record_path = tmp_path / stage.directory / "stage.json"
    record = json.loads(record_path.read_text())
    assert record["code"] == code_fingerprint() and record["code"]["lerobot"]
    assert run_stages([stage], tmp_path, progress=False) == []
    assert "note:" not in capsys.readouterr().out
    other = {**record["code"], "commit": "0123456789" * 4, "dirty": False}
    record_path.write_text(json.dumps({**record, "code": other}))
    assert run_stages([stage], tmp_path, progress=False) == []  # kept, not made again
    assert "note: 1 done stages (eval/first) were made by commit 0123456789, lerobot" in capsys.readouterr().out


def test_sigterm_during_a_stage_ends_its_tool_before_the_lock_is_released(tmp_path):
    """Killing egox-experiment with SIGTERM (a scheduler's stop) must not leave its lerobot-train running while a
    second run could take the folder."""
    script = (
        "import sys, pathlib\n"
        "from lerobot_egox.commands import run_command\n"
        "from lerobot_egox.experiment.runner import run_folder_lock\n"
        "with run_folder_lock(pathlib.Path(sys.argv[1])):\n"
        "    run_command([sys.executable, '-c', 'import time; time.sleep(120)'])\n"
    )
    parent = psutil.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not parent.children() and time.monotonic() < deadline:
        time.sleep(0.1)
    (tool,) = parent.children()
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(timeout=30) == 128 + signal.SIGTERM
    tool.wait(timeout=10)  # raises psutil.TimeoutExpired if the tool outlived the run
    with run_folder_lock(tmp_path):  # and the folder is free again
        pass


def _cmdline(process: psutil.Process) -> list[str]:
    """``process``'s command line; empty once it has ended."""
    try:
        return process.cmdline()
    except psutil.Error:
        return []


def test_a_tool_left_running_by_a_killed_run_keeps_the_folder_locked(tmp_path):
    """``kill -9`` of egox-experiment skips its exit path, so its running tool lives on; a second run must not take
    the folder (and resume or empty the stage under that tool) until the tool has ended."""
    script = (
        "import sys, pathlib\n"
        "from lerobot_egox.experiment.runner import run_folder_lock, run_stage\n"
        "from lerobot_egox.experiment.stages import Stage\n"
        "root = pathlib.Path(sys.argv[1])\n"
        "sleep = (sys.executable, '-c', 'import time; time.sleep(120)')\n"
        "with run_folder_lock(root):\n"
        "    run_stage(Stage('eval/sleep', 'eval', sleep, (), 'a' * 64, 'eval/sleep-aaaaaaaaaa', 1.0), root)\n"
    )
    parent = psutil.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.DEVNULL)
    deadline, tools = time.monotonic() + 60, []
    tool_cmdline = [sys.executable, "-c", "import time; time.sleep(120)"]
    while not tools and time.monotonic() < deadline:
        # the stage's tool by its whole command line: not the git of its code fingerprint, nor a child forked but not
        # yet exec'd, whose command line is still the parent's (which holds the tool's as text)
        tools = [child for child in parent.children() if _cmdline(child) == tool_cmdline]
        time.sleep(0.1)
    (tool,) = tools
    parent.kill()
    parent.wait(timeout=30)
    assert tool.is_running()
    with pytest.raises(RunFolderBusy, match="or a tool one started"), run_folder_lock(tmp_path):
        pass
    tool.kill()
    tool.wait(timeout=30)
    with run_folder_lock(tmp_path):  # free once the tool has ended
        pass
