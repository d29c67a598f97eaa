"""A button box on a serial port.

Two kinds exist in workshops:

* Arduino-style boxes that *send* something when pressed: a line
  (``mode = "line"``, e.g. ``"SCAN\\n"``) or a single byte (``mode = "byte"``).
  Read with pyserial (any ``serial_for_url`` URL), testable on a pty.
* Bare switches wired between a modem control line and ground/DTR
  (``mode = "cts" | "dsr" | "cd" | "ri"``): nothing is sent; the line
  changes. :class:`ModemLineWatcher` blocks in ``ioctl(TIOCMIWAIT)`` until
  the line changes and reads it with ``TIOCMGET``; a press is the line
  becoming active. The watcher takes a :class:`ModemLines` port object, so
  tests drive it with a port whose lines they set (ptys have no modem lines).
"""

from __future__ import annotations

import array
import fcntl
import logging
import termios
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol, Self

from drivers.config import Setting
from drivers.errors import DeviceError, DeviceNotFoundError
from drivers.triggers.base import Debouncer, Trigger, TriggerEvent

logger = logging.getLogger(__name__)
wire = logging.getLogger(__name__ + ".wire")

MODEM_BITS = {"cts": termios.TIOCM_CTS, "dsr": termios.TIOCM_DSR,
              "cd": termios.TIOCM_CAR, "ri": termios.TIOCM_RNG}


class ModemLines(Protocol):
    """What :class:`ModemLineWatcher` needs from a port."""

    def wait_change(self, mask: int, timeout_s: float) -> bool:
        """Block until a line in ``mask`` changes (True) or ``timeout_s`` passes (False)."""
        ...

    def lines(self) -> int:
        """The ``TIOCM_*`` bits now set."""
        ...


class TtyModemLines:
    """Modem lines of a real tty file descriptor.

    ``TIOCMIWAIT`` has no timeout, so it runs until a line changes; the
    trigger's stop closes the port, which wakes it with an error.
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def wait_change(self, mask: int, timeout_s: float) -> bool:
        fcntl.ioctl(self.fd, termios.TIOCMIWAIT, mask)
        return True

    def lines(self) -> int:
        buf = array.array("i", [0])
        fcntl.ioctl(self.fd, termios.TIOCMGET, buf, True)
        return int(buf[0])


class ModemLineWatcher:
    """Presses from a modem line going active, debounced on ``clock``."""

    def __init__(self, port: ModemLines, line: str, debounce_s: float = 0.05,
                 clock: Callable[[], float] | None = None) -> None:
        self.port = port
        self.bit = MODEM_BITS[line]
        self.line = line
        self._debounce = Debouncer(debounce_s)
        self._clock = clock or time.monotonic
        self._was_active = bool(port.lines() & self.bit)

    def poll(self, timeout_s: float = 0.5) -> bool:
        """Wait for one change; True when it was a (debounced) press."""
        if not self.port.wait_change(self.bit, timeout_s):
            return False
        active = bool(self.port.lines() & self.bit)
        pressed = active and not self._was_active
        self._was_active = active
        wire.debug("%s %s", self.line, "active" if active else "inactive")
        return pressed and self._debounce.accept(self._clock())


#: ``mode``: text sent by the box, or the modem line it closes.
MODES = ("line", "byte", *MODEM_BITS)
_MODE = Setting("mode", str, "line", "one of " + ", ".join(MODES), choices=MODES)


class SerialButtonTrigger(Trigger):
    """A serial button box in one of the modes above."""

    TYPE = "serial-button"
    SETTINGS = (
        Setting("port", str, doc="serial device or pyserial URL"),
        _MODE,
        Setting("baudrate", int, 9600, "line/byte modes", minval=1),
        Setting("match", str, "", "line/byte modes: text that triggers; empty: any"),
        Setting("debounce_s", float, 0.05, "presses closer than this are one press", minval=0),
    )

    def __init__(self, name: str, *, port: str, mode: str = "line", baudrate: int = 9600,
                 match: str = "", debounce_s: float = 0.05) -> None:
        super().__init__(name)
        mode = _MODE.check(mode, owner=f"{self.TYPE} trigger")
        self.port = port
        self.mode = mode
        self.baudrate = baudrate
        self.match = match
        self.debounce_s = debounce_s
        self._serial: Any = None  # a pyserial port (untyped library) while running

    @classmethod
    def from_settings(cls, name: str, values: Mapping[str, Any]) -> Self:
        return cls(name, port=values["port"], mode=values["mode"], baudrate=values["baudrate"],
                   match=values["match"], debounce_s=values["debounce_s"])

    def describe(self) -> str:
        return f"waiting for button on {self.port}"

    def _open(self) -> Any:  # a serial.Serial
        import serial

        try:
            return serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=0.2)
        except (serial.SerialException, ValueError) as exc:
            raise DeviceNotFoundError(f"{self.port}: cannot open serial button: {exc}") from exc

    def run(self) -> None:
        self._serial = self._open()
        try:
            if self.mode in MODEM_BITS:
                self._run_modem()
            else:
                self._run_text()
        finally:
            self.close()

    def _run_text(self) -> None:
        import serial

        debounce = Debouncer(self.debounce_s)
        while not self.stopping.is_set():
            try:
                data = self._serial.readline() if self.mode == "line" else self._serial.read(1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if self.stopping.is_set():
                    return
                raise DeviceError(f"{self.port}: serial button read failed: {exc}") from exc
            if not data:
                continue
            wire.debug("%s <- %r", self.port, data)
            text = data.decode("utf-8", "replace").strip()
            if self.mode == "line" and not data.endswith(b"\n"):
                # readline timed out mid-line: keep reading until the newline
                rest = self._serial.read_until(b"\n")
                text = (data + rest).decode("utf-8", "replace").strip()
            if self.match and text != self.match:
                continue
            if not text and self.mode == "line":
                continue
            if debounce.accept(time.monotonic()):
                self.emit(TriggerEvent(self.name, "press", detail={"text": text}))

    def _run_modem(self) -> None:
        watcher = ModemLineWatcher(TtyModemLines(self._serial.fileno()), self.mode, self.debounce_s)
        while not self.stopping.is_set():
            try:
                pressed = watcher.poll()
            except OSError as exc:
                if self.stopping.is_set():
                    return
                raise DeviceError(f"{self.port}: waiting on {self.mode} failed: {exc.strerror}") from exc
            if pressed:
                self.emit(TriggerEvent(self.name, "press", detail={"line": self.mode}))

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except Exception as exc:  # closing a vanished port must not mask why we stop
                logger.debug("closing %s: %s", self.port, exc)
