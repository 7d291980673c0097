"""Publishing goes through LeRobotDataset.push_to_hub; the hub boundary (HfApi calls, card upload) is recorded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hub_recorder import HubRecorder

from lerobot_egox import layout
from lerobot_egox.dataset_converters.hub import dataset_card_text, push_dataset
from lerobot_egox.validation import validate_dataset


def test_push_uploads_the_dataset_with_an_egox_card(
    two_embodiment_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    hub = HubRecorder(monkeypatch, hub_dir=tmp_path / "hub")
    push_dataset(two_embodiment_dataset, "someone/egox_test", private=True)
    assert hub.call("create_repo") == {
        "repo_id": "someone/egox_test",
        "private": True,
        "repo_type": "dataset",
        "exist_ok": True,
    }
    upload = hub.call("upload_folder")
    assert Path(upload["folder_path"]) == two_embodiment_dataset and upload["repo_id"] == "someone/egox_test"
    assert upload["ignore_patterns"] == ["images/"]  # videos, data and meta (egox.json included) go up
    assert validate_dataset(tmp_path / "hub" / "someone/egox_test") == []  # what went up is a whole EgoX dataset
    assert hub.call("upload_file")["repo_id"] == "someone/egox_test"
    card = hub.card
    assert "EgoX schema version 1" in card
    assert "| `g1` | 1 | 2 | 60 | `observation.state@g1`, `action@g1` |" in card
    assert "| `xarm7` | 3 | 2 | 60 | `observation.state@xarm7`, `action@xarm7` |" in card
    assert layout.FRAME_CONVENTION in card
    assert "**Source:** synthetic" in card
    assert "pip install lerobot_policy_egox" in card
    assert "lerobot-train --policy.type=mxt_plus --dataset.repo_id=someone/egox_test" in card
    assert "--env.type=egox --env.embodiment=g1 --env.task=sort --env.variant=id" in card
    assert "lerobot-rollout" not in card
    for tag in ("egox", "embodiment:g1", "embodiment:xarm7", "LeRobot"):
        assert f"- {tag}" in card
    assert hub.call("create_tag")["tag"].startswith("v3")


META = {
    "egox_schema": 1,
    "robot_type": "egox",
    "fps": 15,
    "image_size": [96, 96],
    "frame_convention": "F_u ...",
    "embodiments": {"human": {"id": 0}, "z1": {"id": 5}},
    "episodes": {"human": {"episodes": 3, "frames": 90}, "z1": {"episodes": 1, "frames": 40}},
    "sources": [{"source": "egox-collect", "settings": {"embodiment": "z1", "task": "scoop", "variant": "ood"}}],
}


def test_card_text_names_embodiments_statistics_settings_and_the_recorded_env():
    stats = {"observation.state@human": {}, "action@human": {}}
    text = dataset_card_text(META, stats, "someone/human_z1")
    assert "| `human` | 0 | 3 | 90 | `observation.state@human`, `action@human` |" in text
    assert "| `z1` | 5 | 1 | 40 | none: run `egox-validate` on a local copy |" in text
    assert json.dumps(META["sources"][0]["settings"], sort_keys=True) in text
    assert "--env.embodiment=z1 --env.task=scoop --env.variant=ood" in text
    assert "egox-report outputs/eval_z1_scoop_ood" in text
