"""Time for simulators: the real clock, or a fake one tests drive by hand.

A simulated device that "takes 0.4 s to turn the table" calls
``clock.sleep(0.4)``; with :class:`FakeClock` that returns at once and only
advances the clock's reading, so tests of timing stay fast and repeatable.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """What a simulator needs of time."""

    def monotonic(self) -> float:
        """Seconds on a clock that never goes back."""
        ...

    def sleep(self, duration_s: float) -> None:
        """Let ``duration_s`` seconds pass."""
        ...


class SystemClock:
    """The real clock."""

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)


class FakeClock:
    """A clock that moves only when slept on or advanced; thread-safe.

    Parameters
    ----------
    start_s : float
        The first reading.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)
        self._lock = threading.Lock()
        self.slept_s = 0.0  # total time "slept", for tests that check timing

    def monotonic(self) -> float:
        with self._lock:
            return self._now_s

    def sleep(self, duration_s: float) -> None:
        if duration_s < 0:
            raise ValueError(f"sleep duration must be >= 0, got {duration_s}")
        with self._lock:
            self._now_s += duration_s
            self.slept_s += duration_s

    def advance(self, duration_s: float) -> None:
        """Move time forward without counting it as sleep."""
        if duration_s < 0:
            raise ValueError(f"cannot go back in time ({duration_s} s)")
        with self._lock:
            self._now_s += duration_s
