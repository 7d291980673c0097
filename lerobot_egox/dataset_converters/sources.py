"""The recording sources ``egox-convert`` reads, each declared by its own module of this package.

A source module calls :func:`register_source` with a :class:`ConverterSource` (its subcommand name, its own flags and
the function that lists its episodes). ``egox-convert`` makes one subcommand per source that
:func:`converter_sources` finds, so a new source is one new module here and no edit to the command line. The flags
every source shares (``--src``, ``--root``, ``--image_size``, ...) belong to ``egox-convert`` itself.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass

from lerobot_egox.dataset_converters.run import SourceEpisode

_PACKAGE = __name__.rpartition(".")[0]


@dataclass(frozen=True)
class SourceRead:
    """What a source yields for one conversion: its episodes and the settings recorded in ``meta/egox.json``."""

    episodes: list[SourceEpisode]
    settings: dict


@dataclass(frozen=True)
class ConverterSource:
    """One kind of recording ``egox-convert`` converts.

    ``name`` is the subcommand (``egox-convert <name> ...``) and the prefix of the source recorded in
    ``meta/egox.json``; ``add_arguments`` adds the source's own flags to its subcommand; ``read`` turns the parsed
    flags (``args.src``, ``args.root`` and the source's own) and the output image size into a :class:`SourceRead`;
    ``cleanup``, when given, runs once the conversion has ended, whether it succeeded or failed.
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    read: Callable[[argparse.Namespace, tuple[int, int]], SourceRead]
    cleanup: Callable[[argparse.Namespace], None] | None = None


_SOURCES: dict[str, ConverterSource] = {}


def register_source(source: ConverterSource) -> ConverterSource:
    """Make ``source`` a subcommand of ``egox-convert``; a second source of the same name is refused."""
    known = _SOURCES.get(source.name)
    if known is not None and known is not source:
        raise ValueError(f"two converter sources are named {source.name!r}: {known.read} and {source.read}")
    _SOURCES[source.name] = source
    return source


def converter_sources() -> dict[str, ConverterSource]:
    """Every registered source by name, after importing each module of this package (which registers its own)."""
    package = importlib.import_module(_PACKAGE)
    for module in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{_PACKAGE}.{module.name}")
    return dict(sorted(_SOURCES.items()))
