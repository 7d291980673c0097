import pytest

from lerobot_egox.scripts.collect import collect, main
from lerobot_egox.validation import validate_dataset


def test_collect_writes_a_valid_egox_dataset(tmp_path):
    root = tmp_path / "xarm7_sort"
    rc = main(["--embodiment=xarm7", "--task=sort", "--episodes=2", f"--root={root}", "--max-steps=6", "--keep-failed"])
    assert rc == 0
    assert validate_dataset(root) == []
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/xarm7_sort", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == 12


def test_only_successful_episodes_are_kept_by_default(tmp_path):
    root = tmp_path / "none"
    with pytest.raises(RuntimeError, match="only 0 of 1 episodes kept"):
        collect(root, "xarm7", "sort", episodes=1, max_steps=5, max_attempts=2, progress=False)
    assert not root.exists()


def test_successful_expert_episode_is_kept(tmp_path):
    root = tmp_path / "ok"
    counts = collect(root, "xarm7", "sort", episodes=1, seed=1, progress=False)
    assert counts["kept"] == 1 and counts["successes"] == 1 and counts["frames"] > 50
    assert validate_dataset(root) == []
