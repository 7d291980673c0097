"""The code fingerprint of a stage: versions, the package's git commit, and uncommitted changes to its own files."""

import subprocess

import lerobot_egox
from lerobot_egox.experiment import provenance


def git(repo, *args):
    command = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@example.com", *args]
    return subprocess.run(command, check=True, capture_output=True, text=True).stdout.strip()


def fingerprint_of_package_at(monkeypatch, package_file):
    monkeypatch.setattr(lerobot_egox, "__file__", str(package_file))
    return provenance.code_fingerprint()


def test_the_commit_and_uncommitted_changes_to_the_package_are_recorded(tmp_path, monkeypatch):
    repo = tmp_path / "checkout"
    package = repo / "lerobot_egox"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (repo / "README.md").write_text("docs\n")
    git(repo, "init", "-q")
    git(repo, "add", ".")
    git(repo, "commit", "-qm", "first")
    clean = fingerprint_of_package_at(monkeypatch, package / "__init__.py")
    assert clean["commit"] == git(repo, "rev-parse", "HEAD") and clean["dirty"] is False
    (repo / "README.md").write_text("other docs\n")  # outside the package: the code is unchanged
    assert fingerprint_of_package_at(monkeypatch, package / "__init__.py")["dirty"] is False
    (package / "envs.py").write_text("CHANGED = True\n")
    assert fingerprint_of_package_at(monkeypatch, package / "__init__.py")["dirty"] is True
    assert provenance.describe_fingerprint({**clean, "dirty": True}).startswith(
        f"commit {clean['commit'][:10]} (uncommitted changes), lerobot "
    )


def test_outside_a_git_checkout_the_versions_alone_are_recorded(tmp_path, monkeypatch):
    (tmp_path / "lerobot_egox").mkdir()
    fingerprint = fingerprint_of_package_at(monkeypatch, tmp_path / "lerobot_egox" / "__init__.py")
    assert fingerprint["commit"] is None and fingerprint["dirty"] is None
    assert fingerprint["lerobot_egox"] and fingerprint["lerobot"]
    described = provenance.describe_fingerprint(fingerprint)
    assert described == f"{provenance.DISTRIBUTION} {fingerprint['lerobot_egox']}, lerobot {fingerprint['lerobot']}"
    assert provenance.describe_fingerprint(None) == "code not recorded"
