"""Is the daemon's main thread getting anywhere? What the watchdog feeds on.

The state-machine thread says which stage it is in (:meth:`ProgressMonitor.stage`)
and reports each step done within a stage (:meth:`ProgressMonitor.advance`:
a view captured). The watchdog thread asks :meth:`ProgressMonitor.stalled`
every interval; it sends ``WATCHDOG=1`` only on ``None``.

Progress, by stage:

* ``idle``: the loop's heartbeat (it re-enters ``idle`` every 0.25 s).
* ``capturing``: a view captured within the window; a scanner that stops
  answering mid-scan (the driver blocked in a read) shows none.
* geometry stages (``reading``, ``registering``, ``detecting``, ``reflecting``):
  the core has no progress callbacks, so progress is the process using CPU,
  at least :data:`MIN_CPU_SHARE` of one core since the last look. A thread
  deadlocked or blocked in a system call uses none; a numeric step, in
  Python or in a library's worker threads, does.
* ``committing``: I/O, seconds long; the window alone.

And no stage may last longer than ``stage_limit_s``, progress or not: a step
that loops for ever also uses CPU.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

#: Stages whose progress is CPU use (no callbacks inside the core's steps).
CPU_STAGES = frozenset({"reading", "registering", "detecting", "reflecting", "rendering"})
#: Share of one core a computing stage uses at least: a busy core is ~1.0, a blocked daemon
#: (its idle threads) well under 0.01; low, so a machine shared with other work still counts.
MIN_CPU_SHARE = 0.05


def process_cpu_s() -> float:
    """User + system CPU seconds of this process, all threads."""
    times = os.times()
    return times.user + times.system


class ProgressMonitor:
    """The main thread's stage and when it last made progress (thread-safe).

    Parameters
    ----------
    clock : callable, optional
        Monotonic seconds (injected by tests).
    cpu : callable, optional
        CPU seconds used so far (default :func:`process_cpu_s`).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 cpu: Callable[[], float] = process_cpu_s) -> None:
        self._clock = clock
        self._cpu = cpu
        self._lock = threading.Lock()
        now = clock()
        self._stage = "idle"
        self._since_s = now
        self._last_progress_s = now
        self._cpu_mark = (now, cpu())

    @property
    def current(self) -> str:
        return self._stage

    def stage(self, name: str) -> None:
        """The main thread enters stage ``name`` (entering is progress too)."""
        now = self._clock()
        with self._lock:
            if name != self._stage:
                self._since_s = now
            self._stage = name
            self._last_progress_s = now
            self._cpu_mark = (now, self._cpu())

    def advance(self) -> None:
        """One step of the current stage is done (a view captured)."""
        with self._lock:
            self._last_progress_s = self._clock()

    def stalled(self, *, window_s: float, idle_window_s: float, stage_limit_s: float) -> str | None:
        """Why the main thread counts as stalled now, or None while it makes progress."""
        now = self._clock()
        with self._lock:
            stage, age_s = self._stage, now - self._last_progress_s
            if stage == "idle":
                return None if age_s < idle_window_s else f"main loop silent for {age_s:.0f} s"
            in_stage_s = now - self._since_s
            if in_stage_s > stage_limit_s:
                return f"{stage} has run for {in_stage_s:.0f} s (limit {stage_limit_s:.0f} s)"
            if stage in CPU_STAGES:
                mark_s, mark_cpu = self._cpu_mark
                cpu = self._cpu()
                self._cpu_mark = (now, cpu)
                if now > mark_s and (cpu - mark_cpu) >= MIN_CPU_SHARE * (now - mark_s):
                    self._last_progress_s = now
                    return None
            if age_s < window_s:
                return None
            what = "no CPU used" if stage in CPU_STAGES else "no step done"
            return f"{stage}: {what} for {age_s:.0f} s"
