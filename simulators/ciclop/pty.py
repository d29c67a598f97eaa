"""Serve the Horus firmware on a pseudo-terminal, as the board's USB serial port.

The driver opens the pty's slave with pyserial exactly like ``/dev/ttyUSB0``.
Opening it resets the board (the DTR pulse of an Arduino-class board): for
``reset_delay_s`` the bootloader swallows what arrives, then the firmware
powers up and prints its banner. Closing the master is the cable pulled out.
While a move runs the loop lets the firmware's clock advance in small slices,
so real-time ``?`` queries are answered mid-move; a ``FakeClock`` makes moves
finish in a few loop turns.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import threading
import time
import tty

from simulators.ciclop.firmware import HorusFaults, HorusFirmware
from simulators.clock import Clock

logger = logging.getLogger(__name__)

#: Longest slice of clock time the loop lets pass at once while a move runs.
SLICE_S = 0.005


class HorusPty:
    """A :class:`HorusFirmware` on a pty until :meth:`stop`.

    Parameters
    ----------
    faults : HorusFaults
    reset_delay_s : float
        Time from the port being opened to the banner (a real board: ~2 s).
    clock, seed
        Passed to the firmware.
    """

    def __init__(self, faults: HorusFaults | None = None, *, reset_delay_s: float = 0.05,
                 clock: Clock | None = None, seed: int = 0) -> None:
        self.reset_delay_s = reset_delay_s
        self._master, slave = os.openpty()
        tty.setraw(slave)  # raw from the start: the board echoes nothing
        self.path = os.ttyname(slave)
        os.close(slave)    # only the driver holds the slave open, so opens and closes show
        self.firmware = HorusFirmware(self._write, faults, clock, seed)
        self.opens = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="horus-pty", daemon=True)

    def start(self) -> HorusPty:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._close_master()

    def __enter__(self) -> HorusPty:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _close_master(self) -> None:
        if self._master >= 0:
            with contextlib.suppress(OSError):
                os.close(self._master)
            self._master = -1

    def _write(self, data: bytes) -> None:
        if self._master >= 0:
            with contextlib.suppress(OSError):
                os.write(self._master, data)

    def _opened(self) -> float:
        self.opens += 1
        self.firmware.powered = False   # in the bootloader until the delay is over
        return time.monotonic() + self.reset_delay_s

    def _run(self) -> None:
        connected = False
        boot_due: float | None = None
        fw = self.firmware
        while not self._stop.is_set():
            if fw.dropped:
                logger.info("simulated Horus board: connection dropped (fault knob)")
                self._close_master()
                return
            ready, _, _ = select.select([self._master], [], [], 0.0 if fw.busy else 0.01)
            if fw.busy:
                fw.clock.sleep(min(fw.remaining_s(), SLICE_S))
                fw.tick()
            if not ready:
                if not connected:
                    # select times out only while someone holds the slave open: the port was opened.
                    connected, boot_due = True, self._opened()
                if boot_due is not None and time.monotonic() >= boot_due:
                    boot_due = None
                    fw.power_up()
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                # EIO: nobody holds the slave open (port closed). Poll gently.
                connected, boot_due = False, None
                time.sleep(0.01)
                continue
            if not connected:
                connected, boot_due = True, self._opened()
            if boot_due is not None:
                if time.monotonic() < boot_due:
                    continue  # the bootloader swallows bytes while the board restarts
                boot_due = None
                fw.power_up()
            fw.feed(data)
