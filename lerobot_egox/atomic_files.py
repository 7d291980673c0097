"""Writing files so that an interruption, or a second writer, leaves the old file or the new one, never a mix."""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path


def _partial(path: Path) -> Path:
    return path.with_name(f".{path.name}.partial-{uuid.uuid4().hex[:8]}")


def write_text_atomically(path: str | Path, text: str) -> None:
    """Replace ``path`` with ``text`` in one rename."""
    path = Path(path)
    partial = _partial(path)
    try:
        partial.write_text(text)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def copy_atomically(source: str | Path, target: str | Path) -> None:
    """Replace ``target`` with a copy of ``source`` in one rename."""
    target = Path(target)
    partial = _partial(target)
    try:
        shutil.copyfile(source, partial)
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)
