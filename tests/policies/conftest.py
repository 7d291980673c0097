"""Fixtures of the policy tests."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def z1_xarm7_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finetuning target: a new embodiment (z1) and a known one (xarm7) with other statistics."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "z1_xarm7"
    return write_synthetic_dataset(root, embodiments=("z1", "xarm7"), episodes=2, frames=30, seed=7)


@pytest.fixture(scope="session")
def human_z1_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A human (no joints at all, bimanual, moving head) and z1 (no EE joints, no keypoint actions) mixture."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "human_z1"
    return write_synthetic_dataset(root, embodiments=("human", "z1"), episodes=1, frames=24, seed=3)
