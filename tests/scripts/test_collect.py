import json
import re
import subprocess
import sys

import pytest

from lerobot_egox import layout
from lerobot_egox.scripts.collect import DEFAULT_ATTEMPTS_PER_EPISODE, DEFAULT_FRAMES_AFTER_SUCCESS, collect, main
from lerobot_egox.scripts.flags import deprecation_note
from lerobot_egox.validation import validate_dataset


def test_collect_writes_a_valid_egox_dataset_behind_one_progress_bar(tmp_path):
    """The console output of a run: one bar (no ``Map:`` bars from ``datasets``, no FFmpeg notices) and a summary."""
    root = tmp_path / "xarm7_sort"
    command = [sys.executable, "-m", "lerobot_egox.scripts.collect", "--embodiment=xarm7", "--task=sort"]
    command += ["--episodes=2", f"--root={root}", "--max_steps=6", "--keep_failed"]
    run = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines() == [f"{root}: kept 2 episodes (12 frames); expert success 0/2"]
    lines = [line.strip() for line in re.split(r"[\r\n]", run.stderr) if line.strip()]
    assert lines and all(line.startswith("xarm7/sort/id:") for line in lines), run.stderr
    assert lines[-1].startswith("xarm7/sort/id: 100%")
    assert validate_dataset(root) == []
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/xarm7_sort", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == 12


def test_dashed_flags_still_work_with_a_deprecation_note(tmp_path, capsys):
    root = tmp_path / "dashed"
    argv = ["--embodiment=xarm7", "--task=sort", "--episodes=1", f"--root={root}", "--image-size", "32", "32"]
    assert main([*argv, "--max-steps=3", "--keep-failed", "--max-attempts=1", "--repo-id=someone/dashed"]) == 0
    err = capsys.readouterr().err
    for old in ("--image-size", "--max-steps", "--keep-failed", "--max-attempts", "--repo-id"):
        assert deprecation_note("egox-collect", old, old.replace("-", "_").replace("__", "--", 1)) in err
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("someone/dashed", root=root)
    assert ds.num_frames == 3 and list(ds.meta.features[layout.IMAGE_KEY]["shape"][:2]) == [32, 32]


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
    settings = json.loads((root / "meta" / "egox.json").read_text())["sources"][0]["settings"]
    assert settings["seed"] == 1 and settings["max_attempts"] == DEFAULT_ATTEMPTS_PER_EPISODE  # the seeds it may use
    assert settings["frames_after_success"] == DEFAULT_FRAMES_AFTER_SUCCESS
    # the episode goes on after the first solved step, as the expert's rollout with that tail does
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.rollout import expert_rollout

    env = EgoXEnv("xarm7", "sort", "id", obs_type="agent_pos")
    without_tail = len(list(expert_rollout(env, 1)))
    assert counts["frames"] == len(list(expert_rollout(env, 1, frames_after_success=DEFAULT_FRAMES_AFTER_SUCCESS)))
    assert counts["frames"] > without_tail


def test_retarget_hand_writes_the_human_fingertips_as_the_robot_hand_joints(tmp_path):
    """The kept episode's ee_joints are the retargeting of its own stored fingertips, valid on the robot hand's
    joints only, and the settings name the hand."""

    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egox.embodiments import get_embodiment
    from lerobot_egox.hand_retargeting import hand_retargeter

    root = tmp_path / "human_xarm7"
    collect(root, "human", "sort", episodes=1, max_steps=30, keep_failed=True, progress=False, retarget_hand="xarm7")
    assert validate_dataset(root) == []
    frames = LeRobotDataset("local/human_xarm7", root=root).hf_dataset.with_format("numpy")
    state, mask = np.stack(frames[layout.STATE_KEY]), np.stack(frames[layout.STATE_MASK_KEY])
    ee_joints, right_tips = (layout.STATE.offsets[slot] for slot in ("ee_joints", "right_ee_keypoints"))
    joints = len(get_embodiment("xarm7").ee_joint_names)
    assert mask[:, ee_joints][:, :joints].all() and not mask[:, ee_joints][:, joints:].any()
    tips = {"right": state[:, right_tips].reshape(len(state), 5, 3)}
    expected, _ = hand_retargeter("xarm7").retarget_episode(tips, {"right": np.ones((len(state), 5), bool)})
    np.testing.assert_allclose(state[:, ee_joints][:, :joints], expected[:, :joints], atol=1e-3)
    assert np.ptp(state[:, ee_joints][:, :joints], axis=0).max() > 0.01  # the fingers move
    settings = json.loads((root / "meta" / "egox.json").read_text())["sources"][0]["settings"]
    assert settings["retarget_hand"] == "xarm7"
    assert settings["retarget_ee_joint_names"] == list(get_embodiment("xarm7").ee_joint_names)


def test_retarget_hand_is_for_the_human_only(tmp_path):
    with pytest.raises(ValueError, match="retargets the human's hands"):
        collect(tmp_path / "x", "xarm7", "sort", episodes=1, max_steps=3, progress=False, retarget_hand="g1")
    assert not (tmp_path / "x").exists()
