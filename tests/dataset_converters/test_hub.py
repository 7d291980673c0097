"""Publishing goes through LeRobotDataset.push_to_hub; the hub boundary (HfApi calls, card upload) is recorded."""

from __future__ import annotations

from pathlib import Path

import pytest

from lerobot_egox import layout
from lerobot_egox.dataset_converters.hub import dataset_card_text, push_dataset


class HubRecorder:
    """Stands in for the network at the HfApi boundary and keeps what would have been sent."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        import huggingface_hub
        import huggingface_hub.repocard

        self.calls: list[tuple[str, dict]] = []
        self.card = ""
        for name in (
            "create_repo",
            "upload_folder",
            "upload_large_folder",
            "create_tag",
            "delete_tag",
            "create_branch",
        ):
            monkeypatch.setattr(huggingface_hub.HfApi, name, self._recorder(name))

        def upload_file(**kwargs):
            self.card = Path(kwargs["path_or_fileobj"]).read_text()
            self.calls.append(("upload_file", kwargs))

        monkeypatch.setattr(huggingface_hub.repocard, "upload_file", upload_file)
        monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)

    def _recorder(self, name: str):
        def record(api, *args, **kwargs):
            self.calls.append((name, kwargs))

        return record

    def call(self, name: str) -> dict:
        matches = [kwargs for n, kwargs in self.calls if n == name]
        assert len(matches) == 1, f"{name} called {len(matches)} times"
        return matches[0]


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
