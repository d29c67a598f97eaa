"""The Digitizer-style turntable and laser board over a serial port.

:class:`DigitizerBoard` takes a port path or pyserial URL
(``/dev/serial/by-id/...``, ``/dev/pts/7``, ``loop://``, ``socket://``) or an
already open transport, waits for the banner, refuses unknown or too-old
firmware, and then sends one command at a time, tracking the table angle and
the lasers on the host. ``PROTOCOL.md`` beside this file is the protocol.
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import Any, Protocol

import serial

from drivers.digitizer import protocol
from drivers.digitizer.constants import BAUDRATE, FIRMWARE_NAME, LASERS, MIN_FIRMWARE_VERSION
from drivers.errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    FirmwareError,
    ProtocolError,
)

logger = logging.getLogger(__name__)
wire = logging.getLogger(__name__ + ".wire")

#: Consecutive failed commands after which the board is taken to be gone.
MAX_CONSECUTIVE_FAILURES = 3
#: Resend requests answered for one command before giving up on it.
MAX_RESENDS = 5


class Transport(Protocol):
    """What the board needs from a pyserial ``Serial`` (or anything like it)."""

    timeout: float | None

    def write(self, data: bytes) -> int | None: ...
    def readline(self) -> bytes: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


class DigitizerBoard:
    """Turntable stepper and two line lasers.

    Parameters
    ----------
    port : str or Transport
        A device path / pyserial URL, or an open transport.
    timeout_s : float
        Per-command reply timeout (a move adds its own travel time).
    boot_timeout_s : float
        How long to wait for the banner after opening (the board resets on open, ~2 s).
    line_numbers : bool
        Send ``N<n> ...*<xor>`` lines (the board then checks them and asks for resends).
    speed_deg_s : float
        Table speed set at open.
    """

    def __init__(self, port: str | Transport, *, timeout_s: float = 1.0, boot_timeout_s: float = 3.0,
                 line_numbers: bool = True, speed_deg_s: float = 90.0) -> None:
        self.port = port if isinstance(port, str) else repr(port)
        self._given: Transport | None = None if isinstance(port, str) else port
        self._serial: Transport | None = None
        self.timeout_s = timeout_s
        self.boot_timeout_s = boot_timeout_s
        self.line_numbers = line_numbers
        self.speed_deg_s = speed_deg_s
        self.banner: protocol.Banner | None = None
        self.steps_per_rev = 3200
        self.angle_deg = 0.0
        self.lasers: dict[int, bool] = dict.fromkeys(LASERS, False)
        self.motor_on = False
        self.resends = 0
        self.noise_lines = 0  # garbled lines discarded (a wrong baud rate, a bad cable)
        self._line = 0
        self._failures = 0
        self._gone: str | None = None   # why the board is taken to be gone; commands then fail at once

    # -- life cycle --------------------------------------------------------------------

    def open(self) -> None:
        """Open the port, wait for the banner, check the firmware, read settings."""
        if self._serial is not None:
            return
        self._gone, self._failures = None, 0
        if self._given is not None:
            self._serial = self._given
        else:
            try:
                self._serial = serial.serial_for_url(self.port, baudrate=BAUDRATE, bytesize=8, parity="N",
                                                     stopbits=1, timeout=0.1)
            except (serial.SerialException, OSError, ValueError) as exc:
                raise DeviceNotFoundError(f"{self.port}: cannot open serial port ({exc})") from exc
        try:
            self._handshake()
        except BaseException:
            self._close_port()
            raise

    def _handshake(self) -> None:
        banner = self._wait_banner(self.boot_timeout_s)
        if banner is None:
            # Perhaps it did not reset on open (some USB adapters keep DTR): ask it to.
            self._write(protocol.SOFT_RESET)
            banner = self._wait_banner(self.boot_timeout_s)
        if banner is None:
            raise FirmwareError(f"{self.port}: no firmware banner within {self.boot_timeout_s:g} s "
                                "(not a DGZ board, or it is not running)")
        self.banner = protocol.parse_banner(banner)
        if self.banner.name != FIRMWARE_NAME:
            raise FirmwareError(f"{self.port}: unknown firmware {self.banner.name!r} (expected {FIRMWARE_NAME})")
        if self.banner.version < MIN_FIRMWARE_VERSION:
            oldest = ".".join(str(v) for v in MIN_FIRMWARE_VERSION)
            raise FirmwareError(f"{self.port}: firmware {self.banner.name} {self.banner.version_text} "
                                f"is too old (need {oldest} or newer)")
        logger.info("%s: %s %s", self.port, self.banner.name, self.banner.version_text)
        self._line = 0
        self.angle_deg, self.motor_on = 0.0, False
        self.lasers = dict.fromkeys(LASERS, False)
        self.steps_per_rev = int(self.settings().get(0, 3200))
        self.command(protocol.speed_command(self.speed_deg_s))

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
        for laser in LASERS:
            with contextlib.suppress(DeviceError):
                self.set_laser(laser, False, force=True)
        with contextlib.suppress(DeviceError):
            self.set_motor(False, force=True)

    def _close_port(self) -> None:
        port, self._serial = self._serial, None
        if port is not None and self._given is None:
            with contextlib.suppress(Exception):
                port.close()

    def __enter__(self) -> DigitizerBoard:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- commands --------------------------------------------------------------------

    def command(self, text: str, *, timeout_s: float | None = None) -> list[str]:
        """Send one command; return its data lines once ``ok`` arrives.

        Timeouts and garbled replies are retried (every command is idempotent);
        the third consecutive failure raises :class:`DeviceDisconnectedError`.

        Raises
        ------
        ProtocolError
            The board answered ``error:<code>`` (not retried: it will say so again).
        DeviceDisconnectedError
            The port went away, or three commands in a row failed.
        """
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        if self._gone is not None:
            raise DeviceDisconnectedError(f"{self.port}: board is gone ({self._gone})")
        while True:
            try:
                lines = self._exchange(text, timeout_s)
            except DeviceDisconnectedError as exc:
                self._gone = str(exc)
                raise
            except (DeviceTimeoutError, ProtocolError) as exc:
                if isinstance(exc, _BoardError):
                    self._failures = 0
                    raise
                self._failures += 1
                logger.warning("%s: %s failed (%s), %d in a row", self.port, text, exc, self._failures)
                if self._failures >= MAX_CONSECUTIVE_FAILURES:
                    self._gone = f"{self._failures} consecutive failures"
                    raise DeviceDisconnectedError(
                        f"{self.port}: {self._failures} consecutive failures, last: {exc}") from exc
                continue
            self._failures = 0
            return lines

    def _exchange(self, text: str, timeout_s: float) -> list[str]:
        port = self._require_open()
        if self.line_numbers:
            self._line += 1
            number: int | None = self._line
        else:
            number = None
        self._write(protocol.encode_line(text, number))
        data: list[str] = []
        resends = 0
        deadline = time.monotonic() + timeout_s
        while True:
            raw = self._readline(port, deadline, text)
            try:
                reply = protocol.parse_reply(raw)
            except ProtocolError as exc:
                self.noise_lines += 1
                logger.warning("%s: discarding line noise %r (%s)", self.port, raw[:40], exc)
                continue
            if reply.kind == "ok":
                return data
            if reply.kind == "error":
                raise _BoardError(f"{self.port}: {text!r} answered error:{reply.code} ({reply.error_message})")
            if reply.kind == "resend":
                resends += 1
                self.resends += 1
                if resends > MAX_RESENDS or number is None:
                    raise ProtocolError(f"{self.port}: board keeps asking to resend {text!r}")
                logger.info("%s: board asks to resend line %d", self.port, reply.line)
                self._line = reply.line
                self._write(protocol.encode_line(text, reply.line))
                deadline = time.monotonic() + timeout_s
                continue
            if reply.kind == "banner":
                # An unexpected reset: the board forgot its state, ours is stale.
                raise DeviceDisconnectedError(f"{self.port}: board reset during {text!r}")
            data.append(reply.text)

    def _readline(self, port: Transport, deadline: float, text: str) -> bytes:
        buffer = b""
        while True:
            try:
                chunk = port.readline()
            except serial.SerialException as exc:
                raise DeviceDisconnectedError(f"{self.port}: port went away ({exc})") from exc
            except OSError as exc:
                raise DeviceDisconnectedError(f"{self.port}: port went away ({exc})") from exc
            if chunk:
                wire.debug("%s <- %r", self.port, chunk)
                buffer += chunk
                if buffer.endswith(b"\n"):
                    return buffer
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"{self.port}: no reply to {text!r} within the timeout")

    def _wait_banner(self, timeout_s: float) -> str | None:
        port = self._require_open()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                raw = self._readline(port, deadline, "the banner")
            except DeviceTimeoutError:
                return None
            with contextlib.suppress(ProtocolError):
                reply = protocol.parse_reply(raw)
                if reply.kind == "banner":
                    return reply.text
        return None

    def _write(self, data: bytes) -> None:
        port = self._require_open()
        wire.debug("%s -> %r", self.port, data)
        try:
            port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnectedError(f"{self.port}: port went away ({exc})") from exc

    def _require_open(self) -> Transport:
        if self._serial is None:
            raise DeviceDisconnectedError(f"{self.port}: board is not open")
        return self._serial

    # -- typed operations ----------------------------------------------------------------

    def settings(self) -> dict[int, float]:
        return protocol.parse_settings(self.command("$$"))

    def set_steps_per_rev(self, steps: int) -> None:
        self.command(protocol.setting_command(0, steps))
        self.steps_per_rev = int(steps)

    def set_motor(self, on: bool, *, force: bool = False) -> None:
        if force or on != self.motor_on:
            self.command("M17" if on else "M18")
        self.motor_on = on

    def set_laser(self, laser: int, on: bool, *, force: bool = False) -> None:
        if force or self.lasers.get(laser) != on:
            self.command(protocol.laser_command(laser, on))
        self.lasers[laser] = on

    def set_speed(self, speed_deg_s: float) -> None:
        self.command(protocol.speed_command(speed_deg_s))
        self.speed_deg_s = speed_deg_s

    def set_origin(self) -> None:
        self.command("G50")
        self.angle_deg = 0.0

    def move_to(self, angle_deg: float) -> float:
        """Turn to an absolute angle and wait until the move is done; returns the angle reached.

        The board moves in whole steps, so the angle reached is ``angle_deg``
        rounded to the nearest step.
        """
        self.set_motor(True)
        travel_s = abs(angle_deg - self.angle_deg) / self.speed_deg_s
        self.command(protocol.move_command(angle_deg), timeout_s=self.timeout_s + 1.5 * travel_s)
        step_deg = 360.0 / self.steps_per_rev
        self.angle_deg = round(angle_deg / step_deg) * step_deg
        return self.angle_deg

    def read_light(self, sensor: int) -> int:
        lines = self.command(protocol.light_command(sensor))
        if not lines:
            raise ProtocolError(f"{self.port}: no light reading in the reply to M50 T{sensor}")
        return protocol.parse_light(lines[-1], sensor)

    def status(self) -> protocol.Status:
        lines = self.command("?")
        if not lines:
            raise ProtocolError(f"{self.port}: no status line in the reply to '?'")
        return protocol.parse_status(lines[-1])

    def describe(self) -> dict[str, Any]:
        return {"port": self.port, "firmware": self.banner.version_text if self.banner else "",
                "steps_per_rev": self.steps_per_rev, "angle_deg": self.angle_deg}


class _BoardError(ProtocolError):
    """``error:<code>``: the board understood and refused; retrying will not help."""
