"""A stand-in for the network at the Hugging Face hub boundary that records what would have been uploaded."""

from __future__ import annotations

from pathlib import Path

import pytest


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
