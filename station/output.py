"""Keeping stdout clean for machine-readable output; checking output paths before any work."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TextIO

from core.errors import InputError
from core.io.jsonable import dumps, jsonable

#: The old name, still imported by :mod:`station.history.records`.
to_jsonable = jsonable


@contextlib.contextmanager
def stdout_reserved() -> Iterator[TextIO]:
    """Point file descriptor 1 at stderr while the body runs.

    Libraries that write to stdout from C++ (Open3D) cannot be silenced
    from Python alone, so the descriptor itself is moved. Yields a text
    stream bound to the real stdout for the one JSON object.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    real = os.fdopen(os.dup(saved), "w")
    try:
        yield real
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        real.flush()
        real.close()


def print_json(stream: TextIO, obj: object) -> None:
    """Write one JSON object and a newline."""
    stream.write(dumps(obj))
    stream.write("\n")
    stream.flush()


def check_output_file(path: str | Path, suffixes: Iterable[str] | None = None, *,
                      what: str = "output") -> Path:
    """Refuse an output file path the write at the end would fail on, before any work starts.

    Parameters
    ----------
    path : the file to be written (it may exist: it is replaced atomically).
    suffixes : the formats the command can write, e.g. ``(".ply",)``; None for any.
    what : what is written, for the message ("aligned source", "updated model").

    Raises
    ------
    InputError
        A suffix not in ``suffixes``, a directory at ``path``, a regular
        file where a parent directory should be, or a parent that cannot be
        written. Nothing is created.
    """
    path = Path(path)
    if suffixes is not None:
        allowed = tuple(s.lower() for s in suffixes)
        if path.suffix.lower() not in allowed:
            raise InputError(f"cannot write the {what} as {path.suffix or '(no suffix)'!r} "
                             f"(its suffix names the format: use {', '.join(allowed)})", path)
    if path.is_dir():
        raise InputError(f"is a directory; give a file name for the {what}", path)
    _check_parent(path.parent, path)
    return path


def check_output_dir(path: str | Path) -> Path:
    """Refuse an output directory that is a file, or sits below one, before any work starts."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError("is a file; the output must be a directory (created if missing)", path)
    _check_parent(path if path.is_dir() else path.parent, path)
    return path


def _check_parent(directory: Path, path: Path) -> None:
    ancestor = directory
    while not ancestor.exists() and ancestor != ancestor.parent:
        if ancestor.is_symlink():
            raise InputError(f"{ancestor} is a symbolic link to nothing", path)
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"cannot write here: {ancestor} is a file, not a directory", path)
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"cannot write here: directory {ancestor} is not writable", path)


@contextlib.contextmanager
def naming(path: str | Path) -> Iterator[None]:
    """Name ``path`` in an :class:`InputError` raised by the body that names no file.

    The core checks arrays, not files; a command knows which file the array
    came from (a repair refusing a model mesh: the model's file).
    """
    try:
        yield
    except InputError as exc:
        if exc.path is not None:
            raise
        raise type(exc)(exc.problem, path) from exc
