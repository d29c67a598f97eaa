"""The Digitizer-style turntable and laser board over a serial port.

:class:`DigitizerBoard` takes a port path or pyserial URL
(``/dev/serial/by-id/...``, ``/dev/pts/7``, ``loop://``, ``socket://``) or an
already open transport, waits for the banner, refuses unknown or too-old
firmware, and then sends one command at a time, tracking the table angle and
the lasers on the host. ``PROTOCOL.md`` beside this file is the protocol.
"""

from __future__ import annotations

import logging
import time

from drivers.digitizer import protocol
from drivers.digitizer.constants import BAUDRATE, FIRMWARE_NAME, LASERS, MIN_FIRMWARE_VERSION
from drivers.errors import DeviceDisconnectedError, FirmwareError, ProtocolError
from drivers.serialboard import BoardRefusedError, SerialBoard, Transport

logger = logging.getLogger(__name__)
#: Resend requests answered for one command before giving up on it.
MAX_RESENDS = 5


class DigitizerBoard(SerialBoard):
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

    baudrate = BAUDRATE
    read_timeout_s = 0.1
    laser_ids = LASERS
    count_banner_noise = False
    steps_per_rev: int  # read from the board's settings ($0) at open

    def __init__(self, port: str | Transport, *, timeout_s: float = 1.0, boot_timeout_s: float = 3.0,
                 line_numbers: bool = True, speed_deg_s: float = 90.0) -> None:
        super().__init__(port, timeout_s=timeout_s, boot_timeout_s=boot_timeout_s)
        self.line_numbers = line_numbers
        self.speed_deg_s = speed_deg_s
        self.banner: protocol.Banner | None = None
        self.steps_per_rev = 3200
        self.angle_deg = 0.0
        self.lasers: dict[int, bool] = dict.fromkeys(LASERS, False)
        self.motor_on = False
        self._line = 0

    # -- the dialect's hooks -------------------------------------------------------------

    def _handshake(self) -> None:
        banner = self._banner_or_reset(protocol.SOFT_RESET)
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
            reply = self._next_reply(port, deadline, text)
            if reply is None:
                continue
            if reply.kind == "ok":
                return data
            if reply.kind == "error":
                raise BoardRefusedError(f"{self.port}: {text!r} answered error:{reply.code} ({reply.error_message})")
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

    def _parse_reply(self, raw: bytes) -> protocol.Reply:
        return protocol.parse_reply(raw)

    # -- typed operations ----------------------------------------------------------------

    def settings(self) -> dict[int, float]:
        return protocol.parse_settings(self.command("$$"))

    def set_steps_per_rev(self, steps: int) -> None:
        self.command(protocol.setting_command(0, steps))
        self.steps_per_rev = int(steps)

    def set_laser(self, laser: int, on: bool, *, force: bool = False) -> None:
        if force or self.lasers.get(laser) != on:
            self.command(protocol.laser_command(laser, on))
        self.lasers[laser] = on

    def set_speed(self, speed_deg_s: float) -> None:
        self.command(protocol.speed_command(speed_deg_s))
        self.speed_deg_s = speed_deg_s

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
