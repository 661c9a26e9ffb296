"""Output paths of the commands: checked before a run, so that minutes of localization do not end in "Is a
directory", and written with one-line errors naming the option (a full disk included).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hw.errors import SaaError

__all__ = ["OutputError", "check_output_dir", "check_output_file", "writing"]


class OutputError(SaaError):
    """An output file or folder cannot be written; the message names the option (or what it is) and the path."""


def _check_parent(p: Path, what: str) -> None:
    """The nearest existing ancestor of ``p`` must be a folder this process may create entries in."""
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{what} {p}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: folder {parent} is not writable")


def check_output_file(path: str | Path, what: str) -> None:
    """Raise :class:`OutputError` unless ``path`` can be written as a file (it is no folder, no parent is a file)."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{what} {p}: is a directory, expected a file path")
    if p.exists():
        if not os.access(p, os.W_OK):
            raise OutputError(f"{what} {p}: file is not writable")
        return
    _check_parent(p, what)


def check_output_dir(path: str | Path, what: str) -> None:
    """Raise :class:`OutputError` unless ``path`` is, or can be created as, a writable folder."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputError(f"{what} {p}: is a file, expected a folder")
        if not os.access(p, os.W_OK | os.X_OK):
            raise OutputError(f"{what} {p}: folder is not writable")
        return
    _check_parent(p, what)


@contextmanager
def writing(what: str, path: str | Path) -> Iterator[None]:
    """Turn an ``OSError`` while writing ``path`` (no space left, a read-only file system) into one
    :class:`OutputError` line."""
    try:
        yield
    except OSError as err:
        name = f" {err.filename}" if err.filename and str(err.filename) != str(path) else ""
        raise OutputError(f"{what} {path}: cannot write{name}: {err.strerror or err}") from err
