"""What every line-per-command turntable board shares: the port's life cycle and the retrying exchange.

The Digitizer-style board (:class:`drivers.digitizer.board.DigitizerBoard`) and the BQ Ciclop's
(:class:`drivers.ciclop.board.CiclopBoard`) speak different bytes but open, retry, read lines and
close the same way. :class:`SerialBoard` holds that; a dialect supplies the hooks:
:meth:`SerialBoard._handshake` (banner, firmware check, settings), :meth:`SerialBoard._exchange`
(one command's bytes and replies) and :meth:`SerialBoard._parse_reply` (one line decoded).
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, Self

import serial

from drivers.errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    ProtocolError,
)

#: Consecutive failed commands after which the board is taken to be gone.
MAX_CONSECUTIVE_FAILURES = 3


class Transport(Protocol):
    """What the board needs from a pyserial ``Serial`` (or anything like it)."""

    timeout: float | None

    def write(self, data: bytes) -> int | None: ...
    def readline(self) -> bytes: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


class BoardRefusedError(ProtocolError):
    """The board understood the command and refused it; retrying will not help."""


class SerialBoard:
    """A board on a serial port answering one command line at a time, ending each answer with ``ok``.

    Subclasses set :attr:`baudrate`, :attr:`read_timeout_s`, :attr:`laser_ids` and
    :attr:`flush_on_retry`, implement the hooks named in the module docstring plus
    ``set_laser`` (used by :meth:`safe_off`), and keep ``banner``, ``steps_per_rev``,
    ``angle_deg`` and ``motor_on``. Log records go to the subclass's module logger and
    its ``.wire`` child.
    """

    banner: Any
    angle_deg: float
    motor_on: bool

    baudrate: ClassVar[int] = 115200
    #: pyserial's read timeout: how often the line reader looks at the deadline.
    read_timeout_s: ClassVar[float] = 0.1
    #: The lasers :meth:`safe_off` switches off.
    laser_ids: ClassVar[tuple[int, ...]] = ()
    #: Empty the input buffer before a retry, so a late reply to the abandoned try cannot answer it.
    flush_on_retry: ClassVar[bool] = False
    #: Count (and log) garbled lines while waiting for the banner too.
    count_banner_noise: ClassVar[bool] = True

    if TYPE_CHECKING:
        # Read here, never set: a dialect keeps it as an attribute (Digitizer) or
        # derives it from its steps per degree (Horus, a property).
        @property
        def steps_per_rev(self) -> int: ...

    def __init__(self, port: str | Transport, *, timeout_s: float, boot_timeout_s: float) -> None:
        self.port = port if isinstance(port, str) else repr(port)
        self._given: Transport | None = None if isinstance(port, str) else port
        self._serial: Transport | None = None
        self.timeout_s = timeout_s
        self.boot_timeout_s = boot_timeout_s
        self.resends = 0
        self.noise_lines = 0  # garbled lines discarded (a wrong baud rate, a bad cable)
        self._failures = 0
        self._gone: str | None = None   # why the board is taken to be gone; commands then fail at once
        self._log = logging.getLogger(type(self).__module__)
        self._wire = logging.getLogger(type(self).__module__ + ".wire")

    # -- hooks -----------------------------------------------------------------------------------

    def _handshake(self) -> None:
        raise NotImplementedError

    def _exchange(self, text: str, timeout_s: float) -> list[str]:
        raise NotImplementedError

    def _parse_reply(self, raw: bytes) -> Any:
        raise NotImplementedError

    def set_laser(self, laser: int, on: bool, *, force: bool = False) -> None:
        raise NotImplementedError

    # -- what both dialects say alike (M17/M18 motor, G50 origin) -------------------------------

    def set_motor(self, on: bool, *, force: bool = False) -> None:
        if force or on != self.motor_on:
            self.command("M17" if on else "M18")
        self.motor_on = on

    def set_origin(self) -> None:
        self.command("G50")
        self.angle_deg = 0.0

    def describe(self) -> dict[str, Any]:
        return {"port": self.port, "firmware": self.banner.version_text if self.banner else "",
                "steps_per_rev": self.steps_per_rev, "angle_deg": self.angle_deg}

    # -- life cycle ------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port and run the dialect's handshake; the port is closed again if that fails."""
        if self._serial is not None:
            return
        self._gone, self._failures = None, 0
        if self._given is not None:
            self._serial = self._given
        else:
            try:
                self._serial = serial.serial_for_url(self.port, baudrate=self.baudrate, bytesize=8, parity="N",
                                                     stopbits=1, timeout=self.read_timeout_s)
            except (serial.SerialException, OSError, ValueError) as exc:
                raise DeviceNotFoundError(f"{self.port}: cannot open serial port ({exc})") from exc
        try:
            self._handshake()
        except BaseException:
            self._close_port()
            raise

    def close(self) -> None:
        """Lasers off, motor off, port closed. Safe to call twice, and after errors."""
        if self._serial is None:
            return
        try:
            self.safe_off()
        finally:
            self._close_port()

    def safe_off(self) -> None:
        """Switch lasers and motor off, ignoring a board that no longer answers."""
        if self._serial is None:
            return
        for laser in self.laser_ids:
            with contextlib.suppress(DeviceError):
                self.set_laser(laser, False, force=True)
        with contextlib.suppress(DeviceError):
            self.set_motor(False, force=True)

    def _close_port(self) -> None:
        port, self._serial = self._serial, None
        if port is not None and self._given is None:
            with contextlib.suppress(Exception):
                port.close()

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the exchange ----------------------------------------------------------------------------

    def command(self, text: str, *, timeout_s: float | None = None) -> list[str]:
        """Send one command; return its data lines once ``ok`` arrives.

        Timeouts and garbled replies are retried (the commands the drivers send are
        idempotent: absolute moves, laser and motor states); the third consecutive
        failure raises :class:`DeviceDisconnectedError`.

        Raises
        ------
        ProtocolError
            The board refused the command (:class:`BoardRefusedError`, not retried: it will
            say so again).
        DeviceDisconnectedError
            The port went away, the board reset, or three commands in a row failed.
        """
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        if self._gone is not None:
            raise DeviceDisconnectedError(f"{self.port}: board is gone ({self._gone})")
        retry = False
        while True:
            try:
                if retry and self.flush_on_retry:
                    self._flush_input()
                lines = self._exchange(text, timeout_s)
            except DeviceDisconnectedError as exc:
                self._gone = str(exc)
                raise
            except (DeviceTimeoutError, ProtocolError) as exc:
                if isinstance(exc, BoardRefusedError):
                    self._failures = 0
                    raise
                self._failures += 1
                self._log.warning("%s: %s failed (%s), %d in a row", self.port, text, exc, self._failures)
                if self._failures >= MAX_CONSECUTIVE_FAILURES:
                    self._gone = f"{self._failures} consecutive failures"
                    raise DeviceDisconnectedError(
                        f"{self.port}: {self._failures} consecutive failures, last: {exc}") from exc
                retry = True
                continue
            self._failures = 0
            return lines

    def _flush_input(self) -> None:
        port = self._require_open()
        with contextlib.suppress(Exception):
            port.reset_input_buffer()

    def _next_reply(self, port: Transport, deadline: float, what: str, *, count_noise: bool = True) -> Any:
        """The next line decoded, or ``None`` for line noise (counted and logged when ``count_noise``)."""
        raw = self._readline(port, deadline, what)
        try:
            return self._parse_reply(raw)
        except ProtocolError as exc:
            if count_noise:
                self.noise_lines += 1
                self._log.warning("%s: discarding line noise %r (%s)", self.port, raw[:40], exc)
            return None

    def _readline(self, port: Transport, deadline: float, what: str) -> bytes:
        buffer = b""
        while True:
            try:
                chunk = port.readline()
            except (serial.SerialException, OSError) as exc:
                raise DeviceDisconnectedError(f"{self.port}: port went away ({exc})") from exc
            if chunk:
                self._wire.debug("%s <- %r", self.port, chunk)
                buffer += chunk
                if buffer.endswith(b"\n"):
                    return buffer
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"{self.port}: no reply to {what!r} within the timeout")

    def _banner_or_reset(self, soft_reset: bytes, what: str = "the banner",
                         what_after_reset: str = "the banner") -> str | None:
        """The banner after the port opened, else after asking the board to reset; ``None`` if neither."""
        banner = self._wait_banner(self.boot_timeout_s, what)
        if banner is None:
            # Some USB adapters keep DTR and the board does not reset on open: ask it to.
            self._write(soft_reset)
            banner = self._wait_banner(self.boot_timeout_s, what_after_reset)
        return banner

    def _wait_banner(self, timeout_s: float, what: str = "the banner") -> str | None:
        """The banner's text, or ``None`` when none arrives within ``timeout_s``."""
        port = self._require_open()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                reply = self._next_reply(port, deadline, what, count_noise=self.count_banner_noise)
            except DeviceTimeoutError:
                return None
            if reply is not None and reply.kind == "banner":
                return reply.text
        return None

    def _write(self, data: bytes) -> None:
        port = self._require_open()
        self._wire.debug("%s -> %r", self.port, data)
        try:
            port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnectedError(f"{self.port}: port went away ({exc})") from exc

    def _require_open(self) -> Transport:
        if self._serial is None:
            raise DeviceDisconnectedError(f"{self.port}: board is not open")
        return self._serial
