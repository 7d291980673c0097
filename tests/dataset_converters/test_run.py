"""Conversion runs: atomic output, --skip_bad summaries, resuming an interrupted run, refusing mismatched resumes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lerobot_egox import geometry, layout
from lerobot_egox.dataset_converters.run import SourceEpisode, convert, work_dir
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.validation import validate_dataset

SIZE = (32, 32)


def z1_frames(length: int, bad_frame: int | None = None, crash_frame: int | None = None):
    """A small z1 episode; ``bad_frame`` raises a data error there, ``crash_frame`` an unexpected error."""
    for i in range(length):
        if i == bad_frame:
            raise EgoXDataError("broken pose", file="src/bad.hdf5", frame=i, field="transforms/camera")
        if i == crash_frame:
            raise KeyboardInterrupt
        pose = geometry.se3(np.eye(3), [0.4 + 0.01 * i, -0.1, -0.3])
        yield {
            "embodiment": "z1",
            "image": np.full((*SIZE, 3), 3 * i, dtype=np.uint8),
            "task": "scoop",
            "state": {
                "body_pose": np.eye(4),
                "right_ee_pose": pose,
                "right_ee_keypoints": np.zeros((3, 3)),
                "robot_joints": np.full(6, 0.01 * i),
            },
            "action": {"right_ee_pose": pose},
        }


def episodes(*specs: tuple[str, dict]) -> list[SourceEpisode]:
    return [SourceEpisode(name, lambda kw=kw: z1_frames(8, **kw)) for name, kw in specs]


def run(eps: list[SourceEpisode], root: Path, **kwargs):
    return convert(eps, root, source="test", settings={"k": 1}, image_size=SIZE, progress=False, **kwargs)


def test_bad_episode_aborts_and_leaves_nothing(tmp_path: Path):
    root = tmp_path / "out"
    with pytest.raises(EgoXDataError, match="broken pose") as err:
        run(episodes(("a", {}), ("bad", {"bad_frame": 3})), root)
    assert (err.value.file, err.value.frame, err.value.field) == ("src/bad.hdf5", 3, "transforms/camera")
    assert not root.exists()
    assert not any(p.name.startswith(".out.partial") for p in tmp_path.iterdir())


def test_skip_bad_summarises_and_records_skipped_episodes(tmp_path: Path):
    root = tmp_path / "out"
    summary = run(episodes(("a", {}), ("bad", {"bad_frame": 3}), ("c", {})), root, skip_bad=True, shard_episodes=2)
    assert (summary.episodes, summary.frames) == (2, 16)
    assert [s["episode"] for s in summary.skipped] == ["bad"] and "frame 3" in summary.skipped[0]["error"]
    assert "skipped 1 bad episodes" in summary.describe()
    assert validate_dataset(root) == []
    meta = json.loads((root / layout.EGOX_META_FILE).read_text())
    assert meta["sources"] == [{"source": "test", "settings": {"k": 1, "skipped_episodes": ["bad"]}}]
    assert meta["episodes"] == {"z1": {"episodes": 2, "frames": 16}}
    assert not work_dir(root).exists()


def test_interrupted_run_resumes_from_finished_shards(tmp_path: Path):
    root = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run(episodes(("a", {}), ("b", {}), ("c", {"crash_frame": 5})), root, shard_episodes=1)
    assert not root.exists() and work_dir(root).exists()
    summary = run(episodes(("a", {}), ("b", {}), ("c", {})), root, shard_episodes=1, resume=True)
    assert summary.resumed_episodes == 2 and summary.episodes == 3
    assert validate_dataset(root) == []
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/out", root=root)
    assert dataset.meta.total_episodes == 3 and dataset.meta.total_frames == 24
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert stats[layout.embodiment_stats_key(layout.STATE_KEY, "z1")]["count"] == [24]


def test_resume_with_other_settings_is_refused_and_restart_discards(tmp_path: Path):
    root = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run(episodes(("a", {}), ("b", {"crash_frame": 1})), root, shard_episodes=1)
    with pytest.raises(ValueError, match="different source or settings"):
        convert(episodes(("a", {})), root, source="test", settings={"k": 2}, image_size=SIZE, resume=True)
    summary = run(episodes(("a", {}), ("b", {})), root)  # no --resume: start over
    assert summary.resumed_episodes == 0 and summary.episodes == 2


def test_existing_root_needs_overwrite(tmp_path: Path):
    root = tmp_path / "out"
    run(episodes(("a", {})), root)
    with pytest.raises(FileExistsError):
        run(episodes(("a", {})), root)
    assert run(episodes(("a", {}), ("b", {})), root, overwrite=True).episodes == 2


def test_all_bad_raises(tmp_path: Path):
    with pytest.raises(EgoXDataError, match="no episode could be converted"):
        run(episodes(("bad", {"bad_frame": 0})), tmp_path / "out", skip_bad=True)
    assert not (tmp_path / "out").exists() and not work_dir(tmp_path / "out").exists()


def test_resume_with_other_shards_is_refused(tmp_path: Path):
    root = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run(episodes(("a", {}), ("b", {"crash_frame": 1})), root, shard_episodes=1)
    with pytest.raises(ValueError, match="episodes or --shard_episodes differ"):
        run(episodes(("a", {}), ("b", {})), root, shard_episodes=2, resume=True)
    with pytest.raises(ValueError, match="episodes or --shard_episodes differ"):
        run(episodes(("a", {}), ("b", {}), ("c", {})), root, shard_episodes=1, resume=True)
    assert run(episodes(("a", {}), ("b", {})), root, shard_episodes=1, resume=True).resumed_episodes == 1
