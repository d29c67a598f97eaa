"""The BQ Ciclop's board (Horus 0.2 firmware) over a serial port.

:class:`CiclopBoard` takes a port path or pyserial URL (``/dev/ttyUSB0``,
``/dev/serial/by-id/...``, ``/dev/pts/7``) or an open transport, waits for
the banner (the board resets when the port opens), refuses other firmware,
reads the ``$`` settings, and then sends one command at a time as Horus's
own host does (``G1X90``, ``M71T1``), tracking the table angle and lasers on
the host. After each move it asks the board where it is (``?``): the board's
whole steps are the truth. ``PROTOCOL.md`` beside this file is the protocol.
"""

from __future__ import annotations

import logging
import math
import time

from drivers.ciclop import protocol
from drivers.ciclop.constants import (
    BAUDRATE,
    CICLOP_LASERS,
    DEFAULT_ACCELERATION_DEG_S2,
    DEFAULT_MAX_RATE_DEG_S,
    DEFAULT_STEPS_PER_DEG,
    FIRMWARE_NAME,
    FIRMWARE_VERSION,
    SETTING_ACCELERATION,
    SETTING_MAX_RATE,
    SETTING_STEPS_PER_DEG,
    SOFT_RESET,
    STATUS_QUERY,
)
from drivers.errors import DeviceDisconnectedError, FirmwareError, ProtocolError
from drivers.serialboard import BoardRefusedError, SerialBoard, Transport

logger = logging.getLogger(__name__)
#: The firmware holds the stepper this long after a move before it answers (``$1``, ms).
IDLE_LOCK_S = 0.025


def move_time_s(distance_deg: float, speed_deg_s: float, acceleration_deg_s2: float) -> float:
    """How long the firmware's planner takes for one move from rest to rest (trapezoid or triangle)."""
    d = abs(distance_deg)
    if d == 0:
        return 0.0
    v, a = speed_deg_s, acceleration_deg_s2
    if d >= v * v / a:
        return d / v + v / a
    return 2.0 * math.sqrt(d / a)


def round_half_away(value: float) -> int:
    """C's ``lround``: halves away from zero (the firmware's step rounding)."""
    return math.floor(abs(value) + 0.5) * (1 if value >= 0 else -1)


class CiclopBoard(SerialBoard):
    """Turntable stepper, two line lasers and the light sensors of a Ciclop.

    Parameters
    ----------
    port : str or Transport
        A device path / pyserial URL, or an open transport.
    timeout_s : float
        Per-command reply timeout (a move adds its own travel time).
    boot_timeout_s : float
        How long to wait for the banner after opening (the board resets on open, ~2 s).
    speed_deg_s : float
        Table speed (``G1F``, degrees per second; the board caps it at its ``$110``).
    acceleration_deg_s2 : float or None
        Written to the board (``$120``) at open when it differs; ``None`` keeps the board's.
    """

    lasers_wired = CICLOP_LASERS
    baudrate = BAUDRATE
    read_timeout_s = 0.05
    laser_ids = CICLOP_LASERS
    flush_on_retry = True  # a late reply to the abandoned try must not answer the next

    def __init__(self, port: str | Transport, *, timeout_s: float = 1.0, boot_timeout_s: float = 3.0,
                 speed_deg_s: float = 90.0, acceleration_deg_s2: float | None = None) -> None:
        super().__init__(port, timeout_s=timeout_s, boot_timeout_s=boot_timeout_s)
        self.speed_deg_s = speed_deg_s
        self.acceleration_deg_s2 = acceleration_deg_s2
        self.banner: protocol.Banner | None = None
        self.steps_per_deg = DEFAULT_STEPS_PER_DEG
        self.max_rate_deg_s = DEFAULT_MAX_RATE_DEG_S
        self.board_acceleration_deg_s2 = DEFAULT_ACCELERATION_DEG_S2
        self.angle_deg = 0.0
        self.lasers: dict[int, bool] = dict.fromkeys(CICLOP_LASERS, False)
        self.motor_on = False
        # self.resends stays 0: the Horus dialect has no resends; kept for the scanner's report.
        self.alarm_locked = False   # the board said "'$H'|'$X' to unlock" (reset mid-move)
        self._laser_modal = False  # the firmware's M70/M71 modal state: M50T<n> applies it to laser n

    @property
    def steps_per_rev(self) -> int:
        return round_half_away(360.0 * self.steps_per_deg)

    # -- the dialect's hooks ---------------------------------------------------------------------

    def _handshake(self) -> None:
        # Ctrl-X when the board did not reset on open: Horus does so too.
        banner = self._banner_or_reset(SOFT_RESET, "the banner after the port opened", "the banner after Ctrl-X")
        if banner is None:
            raise FirmwareError(f"{self.port}: no firmware banner within {self.boot_timeout_s:g} s "
                                "after the port opened, nor after Ctrl-X (not a Horus board, or it is not running)")
        self.banner = protocol.parse_banner(banner)
        if self.banner.name != FIRMWARE_NAME:
            raise FirmwareError(f"{self.port}: unknown firmware {self.banner.name!r} (expected {FIRMWARE_NAME})")
        if self.banner.version_text != FIRMWARE_VERSION:
            raise FirmwareError(f"{self.port}: firmware {self.banner.name} {self.banner.version_text} is not "
                                f"{FIRMWARE_VERSION} (flash Horus {FIRMWARE_VERSION}, as Horus itself asks)")
        logger.info("%s: %s %s", self.port, self.banner.name, self.banner.version_text)
        self.angle_deg, self.motor_on, self._laser_modal = 0.0, False, False
        self.lasers = dict.fromkeys(CICLOP_LASERS, False)
        settings = self.settings()
        if self.alarm_locked:
            self.command("$X")
            self.alarm_locked = False
        self.steps_per_deg = settings.get(SETTING_STEPS_PER_DEG, DEFAULT_STEPS_PER_DEG)
        self.max_rate_deg_s = settings.get(SETTING_MAX_RATE, DEFAULT_MAX_RATE_DEG_S)
        self.board_acceleration_deg_s2 = settings.get(SETTING_ACCELERATION, DEFAULT_ACCELERATION_DEG_S2)
        if not self.steps_per_deg > 0 or not self.max_rate_deg_s > 0 or not self.board_acceleration_deg_s2 > 0:
            raise FirmwareError(f"{self.port}: board settings $100/$110/$120 must be positive, got {settings}")
        wanted = self.acceleration_deg_s2
        if wanted is not None and abs(wanted - self.board_acceleration_deg_s2) > 1e-3:
            self.command(protocol.setting_command(SETTING_ACCELERATION, wanted))
            self.board_acceleration_deg_s2 = wanted
        self.set_speed(self.speed_deg_s)
        self.set_origin()

    def _exchange(self, text: str, timeout_s: float) -> list[str]:
        port = self._require_open()
        self._write(protocol.encode_line(text))
        data: list[str] = []
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._next_reply(port, deadline, text)
            if reply is None:
                continue
            if reply.kind == "ok":
                return data
            if reply.kind == "error":
                raise BoardRefusedError(f"{self.port}: {text!r} answered {reply.text!r} ({reply.error_message})")
            if reply.kind in ("banner", "alarm"):
                # An unexpected reset: the board forgot its state, ours is stale.
                raise DeviceDisconnectedError(f"{self.port}: board reset during {text!r} ({reply.text})")
            if reply.kind == "feedback":
                if "$X" in reply.text:
                    self.alarm_locked = True
                    logger.info("%s: board says %s", self.port, reply.text)
                else:
                    data.append(reply.text)   # $G, $#, $I print their answers in brackets
                continue
            if reply.kind == "status":
                continue  # a late answer to a '?' of ours
            data.append(reply.text)

    def _parse_reply(self, raw: bytes) -> protocol.Reply:
        return protocol.parse_reply(raw)

    # -- typed operations -----------------------------------------------------------------------

    def settings(self) -> dict[int, float]:
        return protocol.parse_settings(self.command("$$"))

    def status(self, *, timeout_s: float | None = None) -> protocol.Status:
        """A real-time ``?`` report: the firmware answers it at once, even mid-move, with no ``ok``."""
        port = self._require_open()
        what = "the status query '?'"
        self._write(STATUS_QUERY)
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            reply = self._next_reply(port, deadline, what)
            if reply is not None and reply.kind == "status":
                return protocol.parse_status(reply.text)
            if reply is not None and reply.kind in ("banner", "alarm"):
                raise DeviceDisconnectedError(f"{self.port}: board reset during '?' ({reply.text})")

    def set_laser(self, laser: int, on: bool, *, force: bool = False) -> None:
        if force or self.lasers.get(laser) != on:
            self.command(protocol.laser_command(laser, on))
        self.lasers[laser] = on
        self._laser_modal = on

    def set_speed(self, speed_deg_s: float) -> None:
        self.command(protocol.speed_command(speed_deg_s))
        self.speed_deg_s = speed_deg_s

    def quantise(self, angle_deg: float) -> float:
        """The angle the board reaches for ``angle_deg``: the nearest whole step."""
        return round_half_away(angle_deg * self.steps_per_deg) / self.steps_per_deg

    def move_to(self, angle_deg: float) -> float:
        """Turn to an absolute angle; the board answers ``ok`` once the move has finished.

        Returns the angle the board reports it reached (whole steps).
        """
        self.set_motor(True)
        target = self.quantise(angle_deg)
        speed = min(self.speed_deg_s, self.max_rate_deg_s)
        travel_s = move_time_s(target - self.angle_deg, speed, self.board_acceleration_deg_s2) + IDLE_LOCK_S
        # The angle as asked (as Horus sends it): the board rounds to its own exact steps per degree,
        # of which $$ prints only 3 decimals; where it stopped is read back below.
        self.command(protocol.move_command(angle_deg), timeout_s=self.timeout_s + 1.5 * travel_s)
        reported = self.status().machine_deg
        if abs(reported - target) > 1.0 / self.steps_per_deg + 1e-3:
            raise ProtocolError(f"{self.port}: table asked to {target:.3f} deg reports {reported:.3f} deg")
        self.angle_deg = reported
        return reported

    def read_light(self, sensor: int) -> int:
        """Read light sensor (ADC channel) ``sensor``, 0..1023.

        The firmware applies its laser mode (the last M70/M71) to laser
        ``sensor`` on every line, this one too; the host's laser state follows.
        """
        lines = self.command(protocol.light_command(sensor))
        if sensor in self.lasers:
            self.lasers[sensor] = self._laser_modal
        if not lines:
            raise ProtocolError(f"{self.port}: no light reading in the reply to M50T{sensor}")
        return protocol.parse_light(lines[-1])
