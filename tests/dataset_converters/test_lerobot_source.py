"""Reading a LeRobot v3.0 dataset episode by episode: columns, tasks and the episode's own video segment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from robot_recordings import joint_trajectory, write_joint_space_dataset

from lerobot_egox.dataset_converters.lerobot_source import LeRobotSource


def test_episode_columns_tasks_and_video_segment(tmp_path: Path):
    root = write_joint_space_dataset(tmp_path / "src")
    source = LeRobotSource(root)
    assert set(source.tasks.values()) == {"scoop litter 0", "scoop litter 1"}
    rows = source.columns(1, ["observation.state"])
    state, _ = joint_trajectory(1, 40)
    np.testing.assert_allclose(np.stack(rows["observation.state"]), state)
    assert {source.tasks[int(t)] for t in rows["task_index"]} == {"scoop litter 1"}
    # Both episodes share one video file; episode 1's frame i is gray level 80 + 4 i.
    assert source.root / source.meta.get_video_file_path(0, "observation.images.front") == (
        source.root / source.meta.get_video_file_path(1, "observation.images.front")
    )
    frames = list(source.frames(1, "observation.images.front", np.array([0, 5, 39]), (16, 16), rows))
    np.testing.assert_allclose([float(f.mean()) for f in frames], [80, 100, 236], atol=4)  # lossy video
