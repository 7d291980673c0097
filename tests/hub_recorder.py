"""A stand-in for the network at the Hugging Face hub boundary that records what would have been uploaded."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest

HUB_URL = "https://huggingface.co"


class HubRecorder:
    """Stands in for the network at the HfApi boundary and keeps what would have been sent.

    With ``hub_dir``, every uploaded folder is kept under ``hub_dir/<repo_id>`` and :meth:`serve_downloads` makes
    ``hf_hub_download`` answer from there, so an upload can be loaded back as from the hub.
    """

    def __init__(self, monkeypatch: pytest.MonkeyPatch, hub_dir: Path | None = None) -> None:
        import huggingface_hub
        import huggingface_hub.repocard

        self.monkeypatch = monkeypatch
        self.hub_dir = hub_dir
        self.calls: list[tuple[str, dict]] = []
        self.card = ""
        for name in ("upload_large_folder", "create_tag", "delete_tag", "create_branch"):
            monkeypatch.setattr(huggingface_hub.HfApi, name, self._recorder(name))

        def create_repo(api, **kwargs):
            self.calls.append(("create_repo", kwargs))
            return huggingface_hub.RepoUrl(f"{HUB_URL}/{kwargs['repo_id']}")

        def upload_folder(api, **kwargs):
            self.calls.append(("upload_folder", kwargs))
            if self.hub_dir is not None:
                shutil.copytree(kwargs["folder_path"], self.hub_dir / kwargs["repo_id"], dirs_exist_ok=True)
            return SimpleNamespace(repo_url=huggingface_hub.RepoUrl(f"{HUB_URL}/{kwargs['repo_id']}"))

        def upload_file(**kwargs):
            self.card = Path(kwargs["path_or_fileobj"]).read_text()
            self.calls.append(("upload_file", kwargs))

        monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", create_repo)
        monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
        monkeypatch.setattr(huggingface_hub.repocard, "upload_file", upload_file)
        monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", self._validate_recorder())

    def _validate_recorder(self):
        def validate(card, repo_type: str | None = None) -> None:
            self.calls.append(("validate", {"repo_type": repo_type or card.repo_type, "card": str(card)}))

        return validate

    def _recorder(self, name: str):
        def record(api, *args, **kwargs):
            self.calls.append((name, kwargs))

        return record

    def serve_downloads(self, *modules: object) -> None:
        """Make ``hf_hub_download``, as imported by each of ``modules``, read the uploaded files."""

        def hf_hub_download(repo_id: str, filename: str, **kwargs) -> str:
            path = self.hub_dir / repo_id / filename
            if not path.is_file():
                raise FileNotFoundError(f"{filename} was not uploaded to {repo_id}")
            return str(path)

        for module in modules:
            self.monkeypatch.setattr(module, "hf_hub_download", hf_hub_download)

    def call(self, name: str) -> dict:
        matches = [kwargs for n, kwargs in self.calls if n == name]
        assert len(matches) == 1, f"{name} called {len(matches)} times"
        return matches[0]
