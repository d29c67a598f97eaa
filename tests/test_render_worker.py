"""The daemon's render worker process ends when the daemon is SIGKILLed (it cannot stop its pool)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PARENT = """
import os, time
from station.pipeline import render_worker
pool = render_worker()
pool.submit(os.getpid).result(timeout=120)
print(next(iter(pool._processes)), flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_render_worker_exits_when_its_daemon_is_killed() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    assert parent.stdout is not None
    with parent.stdout:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=30)
    deadline = time.monotonic() + 15.0  # the worker looks for its parent once a second
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    gone = not _alive(worker)
    if not gone:
        os.kill(worker, signal.SIGKILL)
    assert gone, "the render worker outlived its SIGKILLed daemon"
