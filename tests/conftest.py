"""Shared fixtures: small generated EgoX datasets, written once per test worker."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

# The default suite draws the same examples on every run (a CI gate must not be flaky); HYPOTHESIS_PROFILE=explore
# searches fresh random examples.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


@pytest.fixture(scope="session")
def two_embodiment_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """xarm7 (unimanual, hand) and g1 (bimanual) episodes in one EgoX dataset, 32x32 images."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "xarm7_g1"
    return write_synthetic_dataset(root, embodiments=("xarm7", "g1"), episodes=2, frames=30, seed=1)
