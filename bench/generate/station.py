"""Running ``station`` commands in this process, as a user runs them, and keeping what they say.

The benchmarks call :func:`station.cli.main` with the arguments a user
would type (so the code path measured is the command's), with file
descriptors 1 and 2 pointed at files for the call: its stdout (``--json``
output) and stderr come back as text, and an exception that escapes the
command (a traceback a user would see) is caught and kept, not raised.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class CommandRun:
    argv: tuple[str, ...]
    code: int
    stdout: str
    stderr: str
    seconds: float
    traceback: str = ""

    @property
    def ok(self) -> bool:
        return self.code == 0 and not self.traceback


def run_station(argv: list[str]) -> CommandRun:
    """``station ARGV...`` in this process; never raises (a traceback is returned in the run)."""
    from station.cli import main

    started = time.perf_counter()
    tb = ""
    with _captured() as (out, err):
        try:
            code = int(main(list(argv)) or 0)
        except SystemExit as exc:  # argparse and friends
            code = int(exc.code) if isinstance(exc.code, int) else 2
        except BaseException:
            code = -1
            tb = traceback.format_exc()
    seconds = time.perf_counter() - started
    return CommandRun(tuple(argv), code, out.getvalue(), err.getvalue(), seconds, tb)


@contextlib.contextmanager
def _captured() -> Iterator[tuple[io.StringIO, io.StringIO]]:
    """fd 1 and fd 2 into temporary files for the body; their text afterwards."""
    out, err = io.StringIO(), io.StringIO()
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        os.dup2(fo.fileno(), 1)
        os.dup2(fe.fileno(), 2)
        try:
            yield out, err
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            fo.seek(0)
            fe.seek(0)
            out.write(fo.read())
            err.write(fe.read())
