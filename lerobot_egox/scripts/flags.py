"""Command-line flags in LeRobot's spelling (underscores: ``--image_size``, like ``lerobot-train --dataset.repo_id``).

Flags once spelled with dashes (``--image-size``) keep working for one release as hidden aliases: they are left out
of ``--help``, and using one prints a deprecation note naming the new spelling.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any


def deprecation_note(prog: str, old: str, new: str) -> str:
    """The line printed when a deprecated spelling is used."""
    return f"{prog}: {old} is deprecated and will be removed in the next release; use {new}"


class _DeprecatedSpelling(argparse.Action):
    """A hidden alias of ``target``: prints :func:`deprecation_note`, then acts as ``target`` would."""

    def __init__(self, option_strings: Sequence[str], dest: str, target: argparse.Action, **_: Any) -> None:
        super().__init__(
            option_strings,
            dest=target.dest,
            nargs=target.nargs,
            type=target.type,
            choices=target.choices,
            metavar=target.metavar,
            default=argparse.SUPPRESS,
            help=argparse.SUPPRESS,
        )
        self.target = target

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        new = self.target.option_strings[0]
        print(deprecation_note(parser.prog, option_string or self.option_strings[0], new), file=sys.stderr)
        self.target(parser, namespace, values, new)


def add_flag(
    parser: argparse.ArgumentParser,
    name: str,
    *,
    deprecated: str | None = None,
    **kwargs: Any,
) -> argparse.Action:
    """``parser.add_argument(name, **kwargs)``; with ``deprecated`` (the old spelling, e.g. ``"--image-size"``),
    also that spelling as a hidden alias that warns when used."""
    action = parser.add_argument(name, **kwargs)
    if deprecated is not None:
        if action.required:
            raise ValueError(f"{name}: a required flag cannot have a deprecated alias (it would not satisfy it)")
        parser.add_argument(deprecated, action=_DeprecatedSpelling, target=action)
    return action
