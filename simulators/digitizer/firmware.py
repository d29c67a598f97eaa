"""The far end of the Digitizer-style board: DGZ firmware served on a pty.

:class:`Firmware` is the board's state machine (bytes in, bytes out) and
parses commands on its own, from ``drivers/digitizer/PROTOCOL.md``; it does
not use the driver's codec. :class:`PtyBoard` serves it on a pseudo-terminal,
a real serial device node the driver opens with pyserial exactly like
``/dev/ttyACM0``: opening the port resets the board (after
``reset_delay_s`` the banner arrives), closing the master end is a cable
pulled out.

Fault knobs (:class:`FirmwareFaults`) follow OctoPrint's virtual printer.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.digitizer.constants import LASERS, SOFT_RESET, STEPS_PER_REV_CHOICES
from simulators.clock import Clock, SystemClock
from simulators.ptyserve import PtyServer

logger = logging.getLogger(__name__)
wire = logging.getLogger(__name__ + ".wire")


@dataclass
class FirmwareFaults:
    """Named faults. Command counts start at 1 with the first command line after a reset.

    Attributes
    ----------
    no_banner : bool
        Never print the banner (a board with other firmware, or a dead one).
    banner : str
        The banner text (set e.g. ``"DGZ 1.0.0 ['$' for help]"`` for too-old firmware).
    stop_answering_after : int or None
        After this many commands, read but never answer.
    drop_after : int or None
        After this many commands, close the port (the USB cable is pulled).
    garbage_at : int or None
        Before answering this command, send a burst of line noise.
    checksum_error_at : int or None
        Reject the numbered line with this line number once, as if corrupted
        on the wire (``rs N<n>``), so the host must resend it.
    """

    no_banner: bool = False
    banner: str = "DGZ 1.3.0 ['$' for help]"
    stop_answering_after: int | None = None
    drop_after: int | None = None
    garbage_at: int | None = None
    checksum_error_at: int | None = None


@dataclass
class BoardState:
    """What the rest of the bench (the camera) needs to know about the board."""

    angle_deg: float = 0.0
    lasers: dict[int, bool] = field(default_factory=lambda: dict.fromkeys(LASERS, False))
    motor_on: bool = False
    moving: bool = False


_NUMBERED = re.compile(rb"^N(\d+) (.*)\*(\d+)$")
_WORD = re.compile(r"([A-Z])(-?\d+(?:\.\d*)?)")


class Firmware:
    """The DGZ firmware: feed it bytes, it calls ``write`` with its replies.

    Parameters
    ----------
    write : callable(bytes)
    faults : FirmwareFaults
    clock : Clock
        Moves take their time on it (a ``FakeClock`` makes them instant).
    seed : int
        For the light sensor's noise and the garbage bytes.
    """

    def __init__(self, write: Callable[[bytes], None], faults: FirmwareFaults | None = None,
                 clock: Clock | None = None, seed: int = 0) -> None:
        self._write = write
        self.faults = faults or FirmwareFaults()
        self.clock: Clock = clock or SystemClock()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self.state = BoardState()
        self.settings: dict[int, float] = {0: 3200.0, 1: 720.0}
        self.commands_seen = 0
        self.resends_requested = 0
        self.dropped = False
        self._buffer = b""
        self._steps = 0
        self._speed_deg_s = 90.0
        self._last_line = 0
        self._checksum_fault_done = False
        self._garbage_done = False

    # -- state the camera reads ----------------------------------------------------

    def snapshot(self) -> BoardState:
        with self._lock:
            return BoardState(self.state.angle_deg, dict(self.state.lasers), self.state.motor_on,
                              self.state.moving)

    # -- byte input ---------------------------------------------------------------

    def reset(self) -> None:
        """Power-on or Ctrl-X: everything off, line numbers forgotten, banner."""
        with self._lock:
            self.state.lasers = dict.fromkeys(LASERS, False)
            self.state.motor_on = False
            self.state.moving = False
        self._buffer = b""
        self._last_line = 0
        self.commands_seen = 0
        if not self.faults.no_banner:
            self._send(f"\r\n{self.faults.banner}\r\n")

    def feed(self, data: bytes) -> None:
        wire.debug("<- %r", data)
        if SOFT_RESET in data:
            # Everything before the last Ctrl-X is dropped with the reset.
            data = data.rsplit(SOFT_RESET, 1)[1]
            self.reset()
        self._buffer += data
        while b"\n" in self._buffer and not self.dropped:
            line, self._buffer = self._buffer.split(b"\n", 1)
            line = line.strip(b"\r ")
            if line:
                self._line(line)

    # -- lines -------------------------------------------------------------------

    def _send(self, text: str) -> None:
        data = text.encode("ascii")
        wire.debug("-> %r", data)
        self._write(data)

    def _line(self, raw: bytes) -> None:
        self.commands_seen += 1
        f = self.faults
        n = self.commands_seen
        if f.drop_after is not None and n > f.drop_after:
            self.dropped = True
            return
        if f.stop_answering_after is not None and n > f.stop_answering_after:
            return
        if f.garbage_at is not None and n >= f.garbage_at and not self._garbage_done:
            self._garbage_done = True
            noise = bytes(self._rng.integers(128, 256, size=12, dtype=np.uint8)) + b"\r\n"
            self._write(noise)
        m = _NUMBERED.match(raw)
        if m:
            number, body, given = int(m.group(1)), m.group(2), int(m.group(3))
            xor = 0
            for byte in raw[: raw.rindex(b"*")]:
                xor ^= byte
            if (f.checksum_error_at == number and not self._checksum_fault_done):
                self._checksum_fault_done = True
                xor ^= 0xFF  # as if a bit flipped on the wire
            if number == self._last_line and xor == given:
                self._send("ok\r\n")  # a repeat after a lost ok: do not execute twice
                return
            if xor != given or number != self._last_line + 1:
                self.resends_requested += 1
                self._send(f"rs N{self._last_line + 1}\r\n")
                return
            self._last_line = number
            raw = body
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            self._send("error:1\r\n")
            return
        lines, code = self._execute(text)
        for out in lines:
            self._send(out + "\r\n")
        self._send("ok\r\n" if code == 0 else f"error:{code}\r\n")

    def _execute(self, text: str) -> tuple[list[str], int]:
        if text == "?":
            return [self._status()], 0
        if text == "$$":
            return [f"$0={int(self.settings[0])} (steps/rev)", f"$1={self.settings[1]:.3f} (max deg/s)"], 0
        if text.startswith("$"):
            return [], self._set(text[1:])
        head, _, rest = text.partition(" ")
        words: dict[str, float] = {}
        for m in _WORD.finditer(rest):
            words[m.group(1)] = float(m.group(2))
        if rest and _WORD.sub("", rest).strip():
            return [], 2
        if head == "G1":
            return [], self._g1(words)
        if head == "G50":
            self._steps = 0
            with self._lock:
                self.state.angle_deg = 0.0
            return [], 0
        if head in ("M17", "M18"):
            with self._lock:
                self.state.motor_on = head == "M17"
            return [], 0
        if head in ("M70", "M71", "M50"):
            laser = int(words.get("T", -1))
            if laser not in LASERS:
                return [], 5
            if head == "M50":
                with self._lock:
                    lit = sum(self.state.lasers.values())
                value = int(np.clip(120 + 400 * lit + self._rng.normal(0, 3), 0, 1023))
                return [f"L{laser}:{value}"], 0
            with self._lock:
                self.state.lasers[laser] = head == "M71"
            return [], 0
        if head == "M110":
            self._last_line = int(words.get("N", 0))
            return [], 0
        return [], 1

    def _set(self, text: str) -> int:
        key, sep, value = text.partition("=")
        try:
            k, v = int(key), float(value)
        except ValueError:
            return 2
        if not sep or k not in self.settings:
            return 6
        if k == 0 and int(v) not in STEPS_PER_REV_CHOICES:
            return 3
        if k == 1 and not v > 0:
            return 3
        self.settings[k] = v
        if k == 0:
            with self._lock:
                self._steps = round(self.state.angle_deg * v / 360.0)
        return 0

    def _g1(self, words: dict[str, float]) -> int:
        if not words or set(words) - {"X", "F"}:
            return 2
        if "F" in words:
            if not 0 < words["F"] <= self.settings[1]:
                return 3
            self._speed_deg_s = words["F"]
        if "X" in words:
            with self._lock:
                motor = self.state.motor_on
            if not motor:
                return 4
            spr = self.settings[0]
            target = round(words["X"] * spr / 360.0)
            duration_s = abs(target - self._steps) * 360.0 / spr / self._speed_deg_s
            with self._lock:
                self.state.moving = True
            self.clock.sleep(duration_s)
            self._steps = target
            with self._lock:
                self.state.angle_deg = target * 360.0 / spr
                self.state.moving = False
        return 0

    def _status(self) -> str:
        with self._lock:
            s = self.state
            lasers = "".join("1" if s.lasers[n] else "0" for n in LASERS)
            return (f"<{'Run' if s.moving else 'Idle'},X:{s.angle_deg:.3f},F:{self._speed_deg_s:.3f},"
                    f"M:{int(s.motor_on)},L:{lasers}>")


class PtyBoard(PtyServer):
    """Serve a :class:`Firmware` on a pty until :meth:`stop`.

    Parameters
    ----------
    faults : FirmwareFaults
    reset_delay_s : float
        Time from the port being opened to the banner (a real board: ~2 s).
    clock, seed
        Passed to the firmware.
    """

    def __init__(self, faults: FirmwareFaults | None = None, *, reset_delay_s: float = 0.05,
                 clock: Clock | None = None, seed: int = 0) -> None:
        super().__init__(reset_delay_s=reset_delay_s, thread_name="digitizer-pty")
        self.firmware = Firmware(self._write, faults, clock, seed)

    def _power_up(self) -> None:
        self.firmware.reset()
