"""Converter sources register themselves and become ``egox-convert`` subcommands with no edit to the command line."""

from __future__ import annotations

import argparse
import json
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from lerobot_egox import layout
from lerobot_egox.dataset_converters import sources
from lerobot_egox.dataset_converters.run import SourceEpisode
from lerobot_egox.dataset_converters.sources import ConverterSource, SourceRead, converter_sources, register_source
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.scripts.convert import main
from lerobot_egox.validation import validate_dataset

FRAMES = 12


def _still_head_frames(path: Path, image_size: tuple[int, int]) -> list[dict]:
    """A human whose head does not move and whose hands are never seen, doing the task the file names."""
    human = get_embodiment("human")
    state, action = ({slot: None for slot in human.slot_sizes(key)} for key in (layout.STATE_KEY, layout.ACTION_KEY))
    frame = {
        "embodiment": "human",
        "image": np.zeros((*image_size, 3), dtype=np.uint8),
        "task": path.read_text().strip(),
        "state": {**state, "body_pose": np.eye(4)},
        "action": {**action, "body_pose": np.eye(4)},
    }
    return [frame] * FRAMES


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suffix", default=".txt", help="episode files")


def _read(args: argparse.Namespace, image_size: tuple[int, int]) -> SourceRead:
    paths = sorted(args.src.glob(f"*{args.suffix}"))
    episodes = [SourceEpisode(path.name, partial(_still_head_frames, path, image_size)) for path in paths]
    return SourceRead(episodes, {"suffix": args.suffix})


STILL_HEAD = ConverterSource(name="still_head", help="a test source", add_arguments=_add_arguments, read=_read)


@pytest.fixture
def registry(monkeypatch: pytest.MonkeyPatch) -> None:
    """The registered sources, restored after the test."""
    monkeypatch.setattr(sources, "_SOURCES", dict(converter_sources()))


def test_the_project_sources_register_themselves():
    assert sorted(converter_sources()) == ["egodex", "hand_tracking", "lerobot"]
    assert all(source.name == name for name, source in converter_sources().items())


def test_a_registered_source_is_an_egox_convert_subcommand(registry, tmp_path: Path, capsys: pytest.CaptureFixture):
    register_source(STILL_HEAD)
    (tmp_path / "src").mkdir()
    for name in ("a", "b"):
        (tmp_path / "src" / f"{name}.text").write_text(f"look at {name}")
    out = tmp_path / "out"
    argv = ["still_head", "--src", str(tmp_path / "src"), "--root", str(out), "--suffix", ".text", "--no_progress"]
    assert main([*argv, "--image_size", "32", "32"]) == 0
    assert f"wrote 2 episodes, {2 * FRAMES} frames" in capsys.readouterr().out
    assert validate_dataset(out) == []
    source = json.loads((out / layout.EGOX_META_FILE).read_text())["sources"][0]
    assert source["source"] == f"still_head:{tmp_path / 'src'}" and source["settings"]["suffix"] == ".text"


def test_two_sources_of_one_name_are_refused(registry):
    register_source(STILL_HEAD)
    register_source(STILL_HEAD)  # registering the same source again changes nothing
    with pytest.raises(ValueError, match="two converter sources are named 'still_head'"):
        register_source(ConverterSource("still_head", "another", _add_arguments, _read))
