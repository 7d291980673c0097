"""Conversion on datatrove's executors: the local pool of 2 workers gives the single-process dataset, a failed task
publishes nothing and a re-run resumes, and the Slurm executor submits the right job array and publish job."""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import dill
import numpy as np
import pytest
from human_recordings import write_egodex_episode, write_mp4
from robot_recordings import ARM_XML, MAPPING, write_joint_space_dataset

from lerobot_egox import layout
from lerobot_egox.dataset_converters.distributed import task_shards
from lerobot_egox.dataset_converters.run import work_dir
from lerobot_egox.scripts.convert import main
from lerobot_egox.validation import validate_dataset

SIZE = ["32", "32"]
EPISODES = {"cup_on_saucer": (40, 40, 36), "stack_blocks": (30, 34)}  # task folder -> source frames per episode


def write_source(src: Path) -> Path:
    """Five EgoDex episodes of two tasks and different lengths."""
    for task, lengths in EPISODES.items():
        for index, length in enumerate(lengths):
            write_egodex_episode(src / task, index, num_frames=length)
    return src


def egox_convert(src: Path, root: Path, *args: str) -> int:
    return main(["egodex", "--src", str(src), "--root", str(root), "--image_size", *SIZE, "--no_progress", *args])


def content(root: Path) -> dict:
    """Everything a dataset holds that must not depend on how it was converted: every frame's decoded values,
    the episodes' metadata, the features, the statistics and ``meta/egox.json``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/x", root=root)
    frames = [
        {key: np.asarray(value) for key, value in dataset[i].items() if key != "task"} for i in range(len(dataset))
    ]
    episodes = dataset.meta.episodes.select_columns(["episode_index", "length", "tasks"]).to_list()
    info = json.loads((root / "meta" / "info.json").read_text())
    return {
        "frames": frames,
        "tasks": [dataset[i]["task"] for i in range(len(dataset))],
        "episodes": episodes,
        "totals": {key: info[key] for key in ("total_episodes", "total_frames", "total_tasks", "fps")},
        "features": info["features"],
        "stats": json.loads((root / "meta" / "stats.json").read_text()),
        "egox": json.loads((root / layout.EGOX_META_FILE).read_text()),
    }


# LeRobot's aggregation combines the shards' own statistics of these columns, which count from 0 in every shard, so a
# merged dataset's differ from a one-shard conversion's (the columns themselves are renumbered right).
RENUMBERED_COLUMNS = ("index", "episode_index")


def assert_same_content(actual: dict, expected: dict, *, except_stats: tuple[str, ...] = ()) -> None:
    assert actual["totals"] == expected["totals"] and actual["episodes"] == expected["episodes"]
    assert actual["features"] == expected["features"] and actual["tasks"] == expected["tasks"]
    assert actual["egox"] == expected["egox"]
    assert len(actual["frames"]) == len(expected["frames"])
    for got, want in zip(actual["frames"], expected["frames"], strict=True):
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    assert actual["stats"].keys() == expected["stats"].keys()
    for key, stats in expected["stats"].items():
        if key in except_stats:
            continue
        for name, value in stats.items():
            np.testing.assert_allclose(actual["stats"][key][name], value, rtol=1e-5, atol=1e-6, err_msg=f"{key}.{name}")


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_source(tmp_path_factory.mktemp("egodex") / "src")


@pytest.fixture(scope="module")
def single_process(source: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """The content of the single-process conversions of ``source``: in one shard (no aggregation), and in the
    three shards of ``--shard_episodes 2``."""
    out = {}
    for name, args in (("one shard", ()), ("three shards", ("--shard_episodes", "2"))):
        root = tmp_path_factory.mktemp("single") / "out"
        assert egox_convert(source, root, *args) == 0
        out[name] = content(root)
    return out


def assert_single_process_content(actual: dict, single_process: dict[str, dict]) -> None:
    assert_same_content(actual, single_process["three shards"])
    assert_same_content(actual, single_process["one shard"], except_stats=RENUMBERED_COLUMNS)


def test_task_shards_cover_every_shard_once():
    assert [list(task_shards(5, rank, 2)) for rank in range(2)] == [[0, 2, 4], [1, 3]]
    assert sorted(k for rank in range(3) for k in task_shards(7, rank, 3)) == list(range(7))


def test_local_executor_with_two_workers_gives_the_single_process_dataset(
    source: Path, single_process: dict[str, dict], tmp_path: Path, capsys: pytest.CaptureFixture
):
    root = tmp_path / "out"
    assert egox_convert(source, root, "--executor", "local", "--workers", "2", "--shard_episodes", "2") == 0
    assert "wrote 5 episodes, 90 frames" in capsys.readouterr().out
    assert validate_dataset(root) == []
    assert_single_process_content(content(root), single_process)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no work directory, logs or staging left


def test_a_robot_source_converts_on_the_local_executor(tmp_path: Path):
    """The lerobot source's episodes (a LeRobotDataset reader and a MuJoCo model each) go to the pool's processes."""
    src = write_joint_space_dataset(tmp_path / "z1_source")
    (tmp_path / "arm.xml").write_text(ARM_XML)
    (tmp_path / "mapping.json").write_text(json.dumps(MAPPING))
    args = ["lerobot", "--src", str(src), "--embodiment", "z1", "--mapping", str(tmp_path / "mapping.json")]
    args += ["--image_size", *SIZE, "--no_progress", "--shard_episodes", "1"]
    assert main([*args, "--root", str(tmp_path / "single")]) == 0
    assert main([*args, "--root", str(tmp_path / "pool"), "--executor", "local", "--workers", "2"]) == 0
    assert_same_content(content(tmp_path / "pool"), content(tmp_path / "single"))


def finished_shards(work: Path) -> dict[str, tuple[int, int]]:
    """The finished shards' records in ``work`` with their files' inode and modification time."""
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in sorted(work.glob("shard-*.json"))}


def test_a_failed_task_publishes_nothing_and_a_rerun_resumes(tmp_path: Path, capsys: pytest.CaptureFixture):
    src = write_source(tmp_path / "src")
    good_video = tmp_path / "good.mp4"
    shutil.copy(src / "stack_blocks" / "1.mp4", good_video)
    write_mp4(src / "stack_blocks" / "1.mp4", 20)  # the last episode's video is too short: its task fails
    root, work = tmp_path / "out", work_dir(tmp_path / "out")
    assert egox_convert(src, root, "--executor", "local", "--workers", "2") == 1  # one shard: nothing to resume
    assert not root.exists() and not work.exists()
    capsys.readouterr()

    # Three shards in a pool of 2: shards 0 and 1 start, shard 2 (the bad episode) when one of them has finished.
    args = ("--executor", "local", "--workers", "2", "--shard_episodes", "2")
    assert egox_convert(src, root, *args) == 1
    err = capsys.readouterr().err
    assert "1.mp4" in err and "field video" in err and "20 frames but the poses have 34" in err
    assert not root.exists()
    finished = finished_shards(work)
    assert finished and "shard-00002.json" not in finished  # the failed shard is not recorded finished
    assert egox_convert(src, root, *args, "--resume") == 1  # still bad: the finished shards are kept as they are
    assert not root.exists()
    assert {name: value for name, value in finished_shards(work).items() if name in finished} == finished

    shutil.copy(good_video, src / "stack_blocks" / "1.mp4")
    capsys.readouterr()
    assert egox_convert(src, root, *args, "--resume") == 0
    out = capsys.readouterr().out
    assert "wrote 5 episodes, 90 frames" in out and "episodes from an earlier run)" in out
    assert validate_dataset(root) == [] and not work.exists()


FAKE_SBATCH = """#!/bin/sh
# Records each submission (its arguments and script) and answers as sbatch does.
n=$(ls "$SBATCH_RECORD" | wc -l)
id=$((1000 + n))
mkdir "$SBATCH_RECORD/$id"
echo "$@" > "$SBATCH_RECORD/$id/args"
for last; do :; done
cp "$last" "$SBATCH_RECORD/$id/script"
echo "Submitted batch job $id"
"""


def test_slurm_executor_submits_a_job_array_then_a_publish_job(
    source: Path,
    single_process: dict[str, dict],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture,
):
    """sbatch is not installed here: a stand-in on PATH records what would be submitted. Then the pickled jobs are
    run as Slurm would run them, array task by array task, and give the single-process dataset."""
    bin_dir, record = tmp_path / "bin", tmp_path / "submitted"
    bin_dir.mkdir(), record.mkdir()
    (bin_dir / "sbatch").write_text(FAKE_SBATCH)
    (bin_dir / "sbatch").chmod(stat.S_IRWXU)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("SBATCH_RECORD", str(record))
    root, logs = tmp_path / "out", tmp_path / "logs"
    args = ("--executor", "slurm", "--partition", "cpu", "--tasks", "2", "--time", "01:30:00", "--shard_episodes", "2")
    assert (
        egox_convert(source, root, *args, "--logs_dir", str(logs), "--env_command", "source /opt/venv/bin/activate")
        == 0
    )
    assert "submitted Slurm job 1000 (2 conversion tasks) and job 1002" in capsys.readouterr().out
    assert not root.exists() and (work_dir(root) / "progress.json").exists()

    jobs = {int(p.name): ((p / "args").read_text(), (p / "script").read_text()) for p in record.iterdir()}
    assert sorted(jobs) == [1000, 1001, 1002, 1003]  # conversion, its stats merge, publish, its stats merge
    convert_args, convert_script = jobs[1000]
    for line in ("--array=0-1", "--partition=cpu", "--time=01:30:00", "--cpus-per-task=2", "--mem-per-cpu=4G"):
        assert f"#SBATCH {line}\n" in convert_script
    assert "source /opt/venv/bin/activate" in convert_script
    assert f"launch_pickled_pipeline {logs / 'convert' / 'executor.pik'}" in convert_script
    assert "--dependency" not in convert_args
    publish_args, publish_script = jobs[1002]
    assert "--dependency=afterok:1000" in publish_args and "#SBATCH --array=0-0\n" in publish_script
    assert f"launch_pickled_pipeline {logs / 'publish' / 'executor.pik'}" in publish_script

    # What each array task runs: the step of the pickled executor for its rank (datatrove's _run_for_rank around it
    # asks scontrol for the node list, which needs a cluster).
    for job in ("convert", "publish"):
        with (logs / job / "executor.pik").open("rb") as f:
            executor = dill.load(f)
        for rank in range(executor.world_size):
            executor.pipeline[0](None, rank, executor.world_size)
    assert_single_process_content(content(root), single_process)
    assert not work_dir(root).exists()


def test_executor_flags_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture):
    for flags, message in (
        (["--workers", "2"], "--workers needs --executor local or --executor slurm"),
        (["--executor", "slurm"], "--executor slurm needs --partition"),
        (["--executor", "local", "--partition", "cpu"], "--partition is a Slurm setting"),
        (["--executor", "local", "--workers", "0"], "must be an integer of at least 1"),
    ):
        with pytest.raises(SystemExit):
            egox_convert(tmp_path, tmp_path / "out", *flags)
        assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
