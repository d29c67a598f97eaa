"""A simulated USB foot pedal: real ``struct input_event`` records into a FIFO.

There is no ``/dev/uinput`` on the station machines, so the pedal trigger's
decoder is exercised through a named pipe: this writes what the kernel
would deliver from ``/dev/input/event*`` (key down, SYN, key up, SYN, with
auto-repeat while held and optional contact bounce). It packs the records
itself rather than using the driver's decoder, so each keeps the other
honest. ``unplug()`` closes the write end: the reader sees end-of-file,
exactly like ``ENODEV`` from a pulled device, and must re-discover.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path

logger = logging.getLogger(__name__)

#: ``struct input_event`` as the kernel lays it out on 64-bit Linux.
_RECORD = struct.Struct("@llHHi")
EV_SYN, EV_KEY, SYN_REPORT = 0, 1, 0
KEY_B = 48  # what many cheap pedals send out of the box


class SimulatedPedal:
    """Write pedal presses to a FIFO at ``path`` (created if missing).

    Parameters
    ----------
    clock : callable returning seconds
        Timestamps for the records (injected so tests control bounce timing).
    """

    def __init__(self, path: str | Path, key_code: int = KEY_B,
                 clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self.key_code = key_code
        self.clock = clock
        self._fd: int | None = None

    def plug(self) -> None:
        """Create the FIFO and open its write end (O_RDWR never blocks on a FIFO)."""
        if not self.path.exists():
            os.mkfifo(self.path, 0o600)
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK)

    def unplug(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def __enter__(self) -> SimulatedPedal:
        self.plug()
        return self

    def __exit__(self, *exc: object) -> None:
        self.unplug()

    def _write(self, records: list[tuple[float, int, int, int]]) -> None:
        if self._fd is None:
            raise RuntimeError("pedal is unplugged")
        data = b"".join(_RECORD.pack(us // 1_000_000, us % 1_000_000, kind, code, value)
                        for us, kind, code, value in ((round(t * 1e6), k, c, v) for t, k, c, v in records))
        os.write(self._fd, data)

    def key(self, value: int, at_s: float | None = None) -> None:
        """One key record (0 up, 1 down, 2 repeat) and its SYN_REPORT."""
        t = self.clock() if at_s is None else at_s
        self._write([(t, EV_KEY, self.key_code, value), (t, EV_SYN, SYN_REPORT, 0)])

    def press(self, *, hold_s: float = 0.0, bounces: int = 0, bounce_gap_s: float = 0.004,
              repeat_every_s: float = 0.033) -> None:
        """A full press: down (with ``bounces`` extra down/up flickers), repeats while held, up.

        Timestamps advance from the clock without sleeping, as a real
        device's burst would read after the fact.
        """
        t = self.clock()
        records: list[tuple[float, int, int, int]] = []
        for _ in range(bounces):
            records += [(t, EV_KEY, self.key_code, 1), (t, EV_SYN, SYN_REPORT, 0)]
            t += bounce_gap_s
            records += [(t, EV_KEY, self.key_code, 0), (t, EV_SYN, SYN_REPORT, 0)]
            t += bounce_gap_s
        records += [(t, EV_KEY, self.key_code, 1), (t, EV_SYN, SYN_REPORT, 0)]
        held = 0.25  # the kernel's default auto-repeat delay
        while held <= hold_s:
            records += [(t + held, EV_KEY, self.key_code, 2), (t + held, EV_SYN, SYN_REPORT, 0)]
            held += repeat_every_s
        t += max(hold_s, 0.05)
        records += [(t, EV_KEY, self.key_code, 0), (t, EV_SYN, SYN_REPORT, 0)]
        self._write(records)
