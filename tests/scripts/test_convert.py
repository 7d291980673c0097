"""``egox-convert`` end to end: each subcommand, bad input exit codes and messages, and --push_to_hub."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "dataset_converters"))
from hub_recorder import HubRecorder
from human_recordings import write_egodex_episode
from robot_recordings import ARM_XML, MAPPING, write_joint_space_dataset

from lerobot_egox import layout
from lerobot_egox.scripts.convert import main
from lerobot_egox.validation import validate_dataset

SIZE = ["32", "32"]


def test_egodex_with_push_to_hub(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture):
    write_egodex_episode(tmp_path / "src" / "cup", 0)
    hub = HubRecorder(monkeypatch)
    out = tmp_path / "out"
    args = ["egodex", "--src", str(tmp_path / "src"), "--root", str(out), "--image_size", *SIZE, "--no_progress"]
    assert main([*args, "--repo_id", "someone/egodex_egox", "--push_to_hub", "--confidence_threshold", "0.3"]) == 0
    assert validate_dataset(out) == []
    assert "wrote 1 episodes, 20 frames" in capsys.readouterr().out
    assert Path(hub.call("upload_folder")["folder_path"]) == out
    assert "| `human` | 0 | 1 | " in hub.card and '"confidence_threshold": 0.3' in hub.card
    meta = json.loads((out / layout.EGOX_META_FILE).read_text())
    assert meta["sources"][0]["source"] == f"egodex:{tmp_path / 'src'}"


def test_push_to_hub_needs_a_repo_id(tmp_path: Path):
    with pytest.raises(SystemExit):
        main(["egodex", "--src", str(tmp_path), "--root", str(tmp_path / "out"), "--push_to_hub"])


def test_bad_file_fails_with_its_name_or_is_skipped(tmp_path: Path, capsys: pytest.CaptureFixture):
    write_egodex_episode(tmp_path / "src" / "cup", 0)
    write_egodex_episode(tmp_path / "src" / "cup", 1, video_frames=30)
    args = ["egodex", "--src", str(tmp_path / "src"), "--image_size", *SIZE, "--no_progress"]
    assert main([*args, "--root", str(tmp_path / "a")]) == 1
    err = capsys.readouterr().err
    assert "1.mp4" in err and "field video" in err and "30 frames but the poses have 40" in err
    assert not (tmp_path / "a").exists()
    assert main([*args, "--root", str(tmp_path / "b"), "--skip_bad"]) == 0
    assert "skipped 1 bad episodes" in capsys.readouterr().out
    assert validate_dataset(tmp_path / "b") == []


def test_lerobot_subcommand(tmp_path: Path):
    src = write_joint_space_dataset(tmp_path / "z1_source")
    (tmp_path / "arm.xml").write_text(ARM_XML)
    (tmp_path / "mapping.json").write_text(json.dumps(MAPPING))
    out = tmp_path / "out"
    args = ["lerobot", "--src", str(src), "--embodiment", "z1", "--mapping", str(tmp_path / "mapping.json")]
    assert main([*args, "--root", str(out), "--image_size", *SIZE, "--no_progress"]) == 0
    assert validate_dataset(out) == []
    assert json.loads((out / layout.EGOX_META_FILE).read_text())["episodes"] == {"z1": {"episodes": 2, "frames": 40}}


def test_missing_source_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture):
    assert main(["hand_tracking", "--src", str(tmp_path / "nope"), "--root", str(tmp_path / "out")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_converted_human_data_merges_with_robot_data(two_embodiment_dataset: Path, tmp_path: Path):
    from lerobot_egox.merging import merge_datasets

    write_egodex_episode(tmp_path / "src" / "cup", 0)
    args = ["egodex", "--src", str(tmp_path / "src"), "--root", str(tmp_path / "human"), "--image_size", *SIZE]
    assert main([*args, "--no_progress"]) == 0
    merged = merge_datasets([tmp_path / "human", two_embodiment_dataset], tmp_path / "merged")
    assert validate_dataset(merged) == []
    meta = json.loads((merged / layout.EGOX_META_FILE).read_text())
    assert set(meta["embodiments"]) == {"human", "xarm7", "g1"}


def test_retarget_hand_flag(tmp_path: Path, capsys: pytest.CaptureFixture):
    write_egodex_episode(tmp_path / "src" / "cup", 0)
    out = tmp_path / "out"
    args = ["egodex", "--src", str(tmp_path / "src"), "--root", str(out), "--image_size", *SIZE, "--no_progress"]
    assert main([*args, "--retarget_hand=xarm7"]) == 0
    assert validate_dataset(out) == []
    settings = json.loads((out / layout.EGOX_META_FILE).read_text())["sources"][0]["settings"]
    assert settings["retarget_hand"] == "xarm7" and len(settings["retarget_ee_joint_names"]) == 16
    with pytest.raises(SystemExit) as exit_info:
        main([*args[:3], "--root", str(tmp_path / "other"), "--retarget_hand=z1"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'z1'" in capsys.readouterr().err
    assert not (tmp_path / "other").exists()
