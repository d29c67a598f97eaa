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

import logging

from simulators.ciclop.firmware import HorusFaults, HorusFirmware
from simulators.clock import Clock
from simulators.ptyserve import PtyServer

logger = logging.getLogger(__name__)

#: Longest slice of clock time the loop lets pass at once while a move runs.
SLICE_S = 0.005


class HorusPty(PtyServer):
    """A :class:`HorusFirmware` on a pty until :meth:`stop`.

    Parameters
    ----------
    faults : HorusFaults
    reset_delay_s : float
        Time from the port being opened to the banner (a real board: ~2 s).
    clock, seed
        Passed to the firmware.
    """

    drop_message = "simulated Horus board: connection dropped (fault knob)"

    def __init__(self, faults: HorusFaults | None = None, *, reset_delay_s: float = 0.05,
                 clock: Clock | None = None, seed: int = 0) -> None:
        super().__init__(reset_delay_s=reset_delay_s, thread_name="horus-pty")
        self.firmware = HorusFirmware(self._write, faults, clock, seed)

    def _poll_timeout_s(self) -> float:
        return 0.0 if self.firmware.busy else 0.01

    def _between_reads(self) -> None:
        fw = self.firmware
        if fw.busy:
            fw.clock.sleep(min(fw.remaining_s(), SLICE_S))
            fw.tick()

    def _opened(self) -> float:
        self.firmware.powered = False   # in the bootloader until the delay is over
        return super()._opened()

    def _power_up(self) -> None:
        self.firmware.power_up()
