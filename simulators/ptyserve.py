"""Serve a simulated serial board's firmware on a pseudo-terminal, as its USB serial port.

The driver opens the pty's slave with pyserial exactly like ``/dev/ttyUSB0``.
Opening it resets the board (the DTR pulse of an Arduino-class board): for
``reset_delay_s`` the bootloader swallows what arrives, then the firmware
powers up and prints its banner. Closing the master is the cable pulled out.
:class:`PtyServer` holds that life cycle; a board's subclass creates its
firmware (with :meth:`PtyServer._write` as its output) and says how it powers up.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import threading
import time
import tty
from typing import Any, ClassVar, Self


class PtyServer:
    """A firmware on a pty until :meth:`stop`.

    Parameters
    ----------
    reset_delay_s : float
        Time from the port being opened to the banner (a real board: ~2 s).
    thread_name : str
        Name of the serving thread.

    Subclasses set ``self.firmware`` (an object with ``feed(bytes)`` and a ``dropped``
    flag) and implement :meth:`_power_up`. Log records go to the subclass's module logger.
    """

    #: Logged when the firmware's fault knob drops the connection.
    drop_message: ClassVar[str] = "simulated board: connection dropped (fault knob)"
    firmware: Any

    def __init__(self, *, reset_delay_s: float, thread_name: str) -> None:
        self.reset_delay_s = reset_delay_s
        self._master, slave = os.openpty()
        tty.setraw(slave)  # raw from the start: the board echoes nothing
        self.path = os.ttyname(slave)
        os.close(slave)    # only the driver holds the slave open, so opens and closes show
        self.opens = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)
        self._log = logging.getLogger(type(self).__module__)

    def start(self) -> Self:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._close_master()

    def __enter__(self) -> Self:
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

    # -- hooks -----------------------------------------------------------------------------------

    def _poll_timeout_s(self) -> float:
        """How long one ``select`` waits for bytes."""
        return 0.02

    def _between_reads(self) -> None:
        """Called after every ``select`` (a board with moves lets its clock advance here)."""

    def _opened(self) -> float:
        """The port was opened (the board resets); returns when the banner is due (monotonic s)."""
        self.opens += 1
        return time.monotonic() + self.reset_delay_s

    def _power_up(self) -> None:
        raise NotImplementedError

    # -- the loop --------------------------------------------------------------------------------

    def _run(self) -> None:
        connected = False
        boot_due: float | None = None
        while not self._stop.is_set():
            if self.firmware.dropped:
                self._log.info(self.drop_message)
                self._close_master()
                return
            ready, _, _ = select.select([self._master], [], [], self._poll_timeout_s())
            self._between_reads()
            if not ready:
                if not connected:
                    # select times out only while someone holds the slave open: the port was opened.
                    connected, boot_due = True, self._opened()
                if boot_due is not None and time.monotonic() >= boot_due:
                    boot_due = None
                    self._power_up()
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
                self._power_up()
            self.firmware.feed(data)
