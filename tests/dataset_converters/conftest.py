"""Fixtures of the converter tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from human_recordings import write_egodex_episode


@pytest.fixture
def egodex_tree(tmp_path: Path) -> Path:
    """An EgoDex tree with two tasks, one episode each."""
    src = tmp_path / "egodex"
    write_egodex_episode(src / "part1" / "cup_on_saucer", 0)
    write_egodex_episode(src / "part1" / "stack_blocks", 3, num_frames=30, description="stack the blocks")
    return src
