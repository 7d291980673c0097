"""``egox-viz --save`` writes a readable .rrd; LeRobot's own ``lerobot-dataset-viz`` works on an EgoX dataset."""

from __future__ import annotations

from pathlib import Path

import pytest

from lerobot_egox import layout
from lerobot_egox.scripts.viz import main


def _entities(path: Path) -> set[str]:
    from rerun.experimental import RrdReader

    return set(RrdReader(path).stream().collect().schema().entity_paths())


def test_egox_viz_saves_a_recording(two_embodiment_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture):
    rrd = tmp_path / "ep.rrd"
    assert main(["--root", str(two_embodiment_dataset), "--episode", "2", "--save", str(rrd)]) == 0
    entities = _entities(rrd)
    assert {
        "/camera/main",
        "/world/body/left_ee",
        "/world/body/right_ee/keypoints",
        "/masks/state/ee_joints",
    } <= entities
    assert main(["--root", str(two_embodiment_dataset), "--episode", "99", "--save", str(rrd)]) == 1
    assert "episode 99 does not exist" in capsys.readouterr().err


def test_lerobot_dataset_viz_reads_egox_datasets(two_embodiment_dataset: Path, tmp_path: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts.lerobot_dataset_viz import visualize_dataset

    dataset = LeRobotDataset("local/xarm7_g1", root=two_embodiment_dataset, episodes=[1])
    import rerun as rr

    rrd = visualize_dataset(dataset, 1, save=True, output_dir=tmp_path, num_workers=0)
    rr.disconnect()  # close LeRobot's global recording so the file is complete
    # LeRobot logs the camera under its key, ``action`` and ``observation.state`` (as ``state``).
    assert {f"/{layout.IMAGE_KEY}", f"/{layout.ACTION_KEY}", "/state"} <= _entities(Path(rrd))


def test_egox_viz_rollout_saves_a_recording(mxt_plus_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture):
    rrd = tmp_path / "rollout.rrd"
    flags = ["--embodiment", "xarm7", "--task", "sort", "--variant", "id", "--seed", "1", "--episode_length", "5"]
    assert main(["rollout", f"--policy.path={mxt_plus_checkpoint}", *flags, "--out", str(rrd)]) == 0
    assert "xarm7/sort/id seed 1: 5 steps, no success, score" in capsys.readouterr().out
    assert {
        "/camera/main",
        "/world/predicted/right_ee",
        "/world/executed/right_ee",
        "/outcome/success",
        "/dreaming/cosine/offset_2",
    } <= _entities(rrd)
    missing = tmp_path / "missing.rrd"
    assert main(["rollout", f"--policy.path={tmp_path / 'nothing'}", *flags, "--out", str(missing)]) == 1
    err = capsys.readouterr().err
    assert "nothing: no policy checkpoint here (config.json is missing)" in err
    assert not missing.exists(), "a failed rollout leaves no recording behind"
