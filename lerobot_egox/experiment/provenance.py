"""Which code made a stage: the versions of ``lerobot_egox`` and ``lerobot`` and, when the package runs from a git
checkout, its commit and whether its files had uncommitted changes.

A stage's key covers its command and inputs, not the code behind the command (the env, the policy's defaults), so a
run folder continued after a code change reuses the stages done before it. Every ``stage.json`` records the
fingerprint of the code that made it, the runner warns about done stages made by other code, and every results row
carries the fingerprints of its training and its evaluation.
"""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path

import lerobot_egox

GIT_TIMEOUT_S = 10
DISTRIBUTION = "lerobot_policy_egox"  # the name pyproject.toml gives the package (LeRobot's plugin naming)


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _git(package_dir: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(package_dir), *args], capture_output=True, text=True, timeout=GIT_TIMEOUT_S
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def code_fingerprint() -> dict[str, str | bool | None]:
    """``lerobot_egox`` and ``lerobot`` versions, the package's git commit and ``dirty`` (uncommitted changes to the
    package's own files); commit and dirty are ``None`` outside a git checkout. Read anew at every call (a commit
    may land while a long run goes on), so the runner takes it just before a stage starts."""
    package_dir = Path(lerobot_egox.__file__).resolve().parent
    commit = _git(package_dir, "rev-parse", "HEAD")
    status = _git(package_dir, "status", "--porcelain", "--", ".") if commit else None
    return {
        "lerobot_egox": _version(DISTRIBUTION),
        "commit": commit,
        "dirty": None if status is None else bool(status),
        "lerobot": _version("lerobot"),
    }


def describe_fingerprint(fingerprint: dict | None) -> str:
    """One line for a table or a warning, e.g. ``commit 1a2b3c4d5e (uncommitted changes), lerobot 0.6.1``."""
    if not fingerprint:
        return "code not recorded"
    if fingerprint.get("commit"):
        code = f"commit {fingerprint['commit'][:10]}" + (" (uncommitted changes)" if fingerprint.get("dirty") else "")
    else:
        code = f"{DISTRIBUTION} {fingerprint.get('lerobot_egox')}"
    return f"{code}, lerobot {fingerprint.get('lerobot')}"
