"""Where a scan cycle's time and memory go: stage durations and peak resident memory.

Each committed version records, in its ``summary``::

    timings_s           {"capture": s, "register": s, "detect": s, "reflect": s,
                         "render": s, "commit": s}   wall seconds per stage
    cycle_s             wall seconds from the trigger's start of capture to committed
    cpu_s               {stage: s}: the daemon process's CPU seconds (all its threads) per
                        stage; beside the wall times they tell a loaded machine from slow code
    peak_memory_mb      the process's peak resident memory during the cycle (MiB)
    peak_memory_source  "VmHWM" (Linux, reset at the cycle's start) or "ru_maxrss"
                        (peak since the process started: an upper bound)

The daemon's stage names (``capturing``, ``registering``, ...) are mapped
to these six by :data:`STAGE_OF_STATE`; a stage the cycle did not run
(a first version reconstructed from the scan has no ``detect``) is absent.
"""

from __future__ import annotations

import os
import resource
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: The stages a version records, in the order a cycle runs them.
STAGES = ("capture", "register", "detect", "reflect", "render", "commit")
#: Daemon state → recorded stage (reading a dropped file is that scan's capture).
STAGE_OF_STATE = {"capturing": "capture", "reading": "capture", "registering": "register",
                  "detecting": "detect", "reflecting": "reflect", "rendering": "render",
                  "committing": "commit"}
_STATUS = Path("/proc/self/status")


def process_cpu_s() -> float:
    """User + system CPU seconds of this process, all threads."""
    times = os.times()
    return times.user + times.system


_CLEAR_REFS = Path("/proc/self/clear_refs")


class StageClock:
    """Wall time per stage of one cycle (thread-safe: the bus reads it from other threads).

    Entering a stage ends the one before; entering a stage already timed
    adds to it (placements: each scan's capture counts).

    Parameters
    ----------
    clock : callable, optional
        Monotonic seconds (injected by tests).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 cpu: Callable[[], float] = process_cpu_s) -> None:
        self._clock = clock
        self._cpu = cpu
        self._cpu_since = 0.0
        self._cpu_done: dict[str, float] = {}
        self._lock = threading.Lock()
        self._done: dict[str, float] = {}
        self._current: str | None = None
        self._since = 0.0
        self._started: float | None = None
        self._ended: float | None = None

    def reset(self) -> None:
        with self._lock:
            self._done, self._current, self._started, self._ended = {}, None, None, None
            self._cpu_done = {}

    def enter(self, state: str) -> None:
        """The cycle enters daemon state ``state``; states that are no stage (idle) just stop the clock."""
        now = self._clock()
        with self._lock:
            self._close(now)
            stage = STAGE_OF_STATE.get(state)
            if stage is not None:
                self._current, self._since, self._cpu_since = stage, now, self._cpu()
                if self._started is None:
                    self._started = now

    def stop(self) -> None:
        """End the current stage and the cycle's wall time."""
        now = self._clock()
        with self._lock:
            self._close(now)
            self._ended = now

    def cpu_s(self) -> dict[str, float]:
        """Finished stages' process CPU seconds, in :data:`STAGES` order."""
        with self._lock:
            return {s: self._cpu_done[s] for s in STAGES if s in self._cpu_done}

    def durations_s(self) -> dict[str, float]:
        """Finished stages' seconds, in :data:`STAGES` order."""
        with self._lock:
            return {s: self._done[s] for s in STAGES if s in self._done}

    def total_s(self) -> float:
        """Wall seconds from the first stage's start to :meth:`stop` (or now): at least the stages' sum."""
        with self._lock:
            if self._started is None:
                return 0.0
            return (self._ended if self._ended is not None else self._clock()) - self._started

    def live(self) -> dict[str, Any] | None:
        """For the state bus: the current stage, its elapsed seconds, the finished stages' seconds."""
        now = self._clock()
        with self._lock:
            if self._current is None and not self._done:
                return None
            return {"stage": self._current,
                    "elapsed_s": round(now - self._since, 3) if self._current else None,
                    "started_at_s": time.time() - (now - self._since) if self._current else None,
                    "done_s": {s: round(self._done[s], 6) for s in STAGES if s in self._done}}

    def _close(self, now: float) -> None:
        if self._current is not None:
            self._done[self._current] = self._done.get(self._current, 0.0) + (now - self._since)
            used = self._cpu() - self._cpu_since
            self._cpu_done[self._current] = self._cpu_done.get(self._current, 0.0) + used
            self._current = None


def reset_peak_memory() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) of this process; False where that is not possible."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def peak_memory_mb() -> tuple[float, str]:
    """This process's peak resident memory in MiB and where it was read.

    ``VmHWM`` from ``/proc/self/status`` (since the last
    :func:`reset_peak_memory`), else ``ru_maxrss`` (since the process began).
    """
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0, "VmHWM"
    except (OSError, ValueError, IndexError):
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes.
    return (peak / 2**20 if sys.platform == "darwin" else peak / 1024.0), "ru_maxrss"


def cycle_summary(clock: StageClock) -> dict[str, Any]:
    """The ``summary`` fields a committed version records (see the module docstring)."""
    peak_mb, source = peak_memory_mb()
    # Microseconds: a stage can be that short (the render wait when the worker is done first).
    return {"timings_s": {k: round(v, 6) for k, v in clock.durations_s().items()},
            "cycle_s": round(clock.total_s(), 4),
            "cpu_s": {k: round(v, 4) for k, v in clock.cpu_s().items()},
            "peak_memory_mb": round(peak_mb, 1), "peak_memory_source": source}
