"""Publishing goes through LeRobotDataset.push_to_hub; the hub boundary (HfApi calls, card upload) is recorded."""

from __future__ import annotations

from pathlib import Path

import pytest
from hub_recorder import HubRecorder

from lerobot_egox import layout
from lerobot_egox.dataset_converters.hub import dataset_card_text, push_dataset


def test_push_uploads_the_dataset_with_an_egox_card(two_embodiment_dataset: Path, monkeypatch: pytest.MonkeyPatch):
    hub = HubRecorder(monkeypatch)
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
    assert hub.call("upload_file")["repo_id"] == "someone/egox_test"
    card = hub.card
    assert "EgoX schema version 1" in card
    assert "`g1` (id 1, 2 episodes)" in card and "`xarm7` (id 3, 2 episodes)" in card
    assert layout.FRAME_CONVENTION in card
    assert "**Source:** synthetic" in card
    for tag in ("egox", "embodiment:g1", "embodiment:xarm7", "LeRobot"):
        assert f"- {tag}" in card
    assert hub.call("create_tag")["tag"].startswith("v3")


def test_card_text_names_embodiments_and_settings():
    meta = {
        "egox_schema": 1,
        "robot_type": "egox",
        "fps": 15,
        "image_size": [96, 96],
        "frame_convention": "F_u ...",
        "embodiments": {"human": {"id": 0}},
        "episodes": {"human": {"episodes": 3, "frames": 90}},
        "sources": [{"source": "egodex:/data", "settings": {"confidence_threshold": 0.5}}],
    }
    text = dataset_card_text(meta)
    assert "`human` (id 0, 3 episodes)" in text and '{"confidence_threshold": 0.5}' in text
