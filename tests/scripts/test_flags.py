"""Flags in LeRobot's underscore spelling on every ``egox-*`` command; old dashed spellings as hidden aliases."""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable

import pytest

from lerobot_egox.scripts import collect, convert, demo, experiment, merge, validate, viz
from lerobot_egox.scripts.flags import add_flag, deprecation_note

# Each egox-* command (its entry point and the argv that prints one of its help pages).
HELP_PAGES: list[tuple[str, Callable[[list[str]], int], list[str]]] = [
    ("egox-collect", collect.main, []),
    ("egox-convert", convert.main, []),
    ("egox-convert egodex", convert.main, ["egodex"]),
    ("egox-convert hand_tracking", convert.main, ["hand_tracking"]),
    ("egox-convert lerobot", convert.main, ["lerobot"]),
    ("egox-demo", demo.main, []),
    ("egox-experiment", experiment.main, []),
    ("egox-merge", merge.main, []),
    ("egox-validate", validate.main, []),
    ("egox-viz", viz.main, []),
]
FLAG = re.compile(r"(?<![\w-])--[a-z][\w.-]*")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="egox-test")
    add_flag(parser, "--image_size", deprecated="--image-size", type=int, nargs=2, default=[96, 96])
    add_flag(parser, "--keep_failed", deprecated="--keep-failed", action="store_true")
    add_flag(parser, "--max_steps", deprecated="--max-steps", type=int)
    return parser


def test_old_and_new_spellings_parse_to_the_same_values(capsys: pytest.CaptureFixture):
    new = _parser().parse_args(["--image_size", "32", "48", "--keep_failed", "--max_steps=7"])
    assert capsys.readouterr().err == ""
    old = _parser().parse_args(["--image-size", "32", "48", "--keep-failed", "--max-steps=7"])
    assert vars(old) == vars(new) == {"image_size": [32, 48], "keep_failed": True, "max_steps": 7}
    assert capsys.readouterr().err.splitlines() == [
        deprecation_note("egox-test", "--image-size", "--image_size"),
        deprecation_note("egox-test", "--keep-failed", "--keep_failed"),
        deprecation_note("egox-test", "--max-steps", "--max_steps"),
    ]


def test_defaults_come_from_the_new_spelling_and_the_old_one_is_hidden(capsys: pytest.CaptureFixture):
    assert vars(_parser().parse_args([])) == {"image_size": [96, 96], "keep_failed": False, "max_steps": None}
    with pytest.raises(SystemExit):
        _parser().parse_args(["--help"])
    help_text = capsys.readouterr().out
    assert "--image_size" in help_text and "--keep_failed" in help_text
    assert "--image-size" not in help_text and "--keep-failed" not in help_text and "--max-steps" not in help_text


def test_old_spelling_keeps_the_type_check():
    with pytest.raises(SystemExit):
        _parser().parse_args(["--max-steps", "seven"])


def test_a_required_flag_cannot_have_an_alias():
    with pytest.raises(ValueError, match="--root"):
        add_flag(argparse.ArgumentParser(), "--root", deprecated="--out-dir", required=True)


@pytest.mark.parametrize(("command", "main", "argv"), HELP_PAGES, ids=[page[0] for page in HELP_PAGES])
def test_every_flag_of_every_command_is_spelled_with_underscores(command, main, argv, capsys: pytest.CaptureFixture):
    with pytest.raises(SystemExit) as exited:
        main([*argv, "--help"])
    assert exited.value.code == 0
    help_text = capsys.readouterr().out
    flags = {flag for flag in FLAG.findall(help_text) if not flag.startswith(("--policy.", "--env."))}
    assert flags, help_text
    assert sorted(flag for flag in flags if "-" in flag[2:]) == [], f"{command}: dashed flags in its help"
