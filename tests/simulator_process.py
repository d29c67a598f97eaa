"""Run ``station simulate ...`` as its own process for a test, as a user would."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence

STATION = [sys.executable, "-m", "station.cli"]


@contextlib.contextmanager
def simulator(args: Sequence[str], *, start_timeout_s: float = 60.0) -> Iterator[list[str]]:
    """Start ``station simulate ARGS``, yield its stdout lines up to ``ready``; SIGTERM must end it with 0."""
    proc = subprocess.Popen([*STATION, "simulate", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        lines: list[str] = []
        deadline = time.monotonic() + start_timeout_s
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.strip())
            if line.startswith("ready"):
                break
        assert lines and lines[-1].startswith("ready"), (lines, proc.stderr.read() if proc.poll() is not None else "")
        yield lines
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        code = proc.wait(timeout=20)
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()
    assert code == 0
