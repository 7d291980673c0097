import dataclasses
import json
import sys

from lerobot_egox.experiment.runner import DONE, PENDING, describe, run_stages, stage_status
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
    assert record["key"] == second.key and record["inputs"] == []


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
