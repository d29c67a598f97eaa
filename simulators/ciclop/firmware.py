"""The Horus 0.2 firmware (BQ Ciclop board) as a state machine: bytes in, bytes out.

Rewritten from the firmware's C source (protocol.c, gcode.c, system.c,
report.c, planner.c), not from the driver: the serial interrupt picks the
real-time characters (``?``, ``!``, ``~``, Ctrl-X) out of the stream at
once, even mid-move; the main loop drops spaces, control bytes and
``(comments)``, upper-cases, and runs a line at each ``\\r`` or ``\\n`` (an
empty line gets no reply). Every G-code line waits for the planner to empty
before it answers (the laser step syncs), so ``ok`` to ``G1X90`` comes when
the table has stopped. Moves accelerate and decelerate (``$110`` max rate,
``$120`` acceleration), in whole steps (``$100`` steps per degree), then hold
the stepper ``$1`` ms before answering. A Ctrl-X mid-move leaves the board
in alarm (``ALARM: Abort during cycle``, ``$X`` unlocks), keeping the
position it had reached; only a power-up (the port opening) zeroes it.

Time passes on an injected clock: :meth:`HorusFirmware.tick` advances a move.
Fault knobs (:class:`~simulators.ciclop.faults.HorusFaults`) follow OctoPrint's virtual printer.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable

import numpy as np

from simulators.ciclop import gcode
from simulators.ciclop.faults import BANNER as BANNER  # where the CLI imports it
from simulators.ciclop.faults import HorusFaults
from simulators.ciclop.planner import Move
from simulators.clock import Clock, SystemClock
from simulators.digitizer.firmware import BoardState

logger = logging.getLogger(__name__)
wire = logging.getLogger(__name__ + ".wire")

RX_BUFFER_BYTES = 127       # the ring buffer holds 128 with one slot kept free
LINE_BUFFER_CHARS = 79
LASER_TIMEOUT_S = 255.0


class HorusFirmware:
    """Feed it bytes; it calls ``write`` with its replies.

    Parameters
    ----------
    write : callable(bytes)
    faults : HorusFaults
    clock : Clock
    seed : int
        The light sensors' noise and the garbage bytes.
    """

    def __init__(self, write: Callable[[bytes], None], faults: HorusFaults | None = None,
                 clock: Clock | None = None, seed: int = 0) -> None:
        self._write = write
        self.faults = faults or HorusFaults()
        self.clock: Clock = clock or SystemClock()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self.settings = gcode.default_settings()   # the EEPROM: kept over resets
        self.steps = 0
        self.dropped = False
        self.hung = False
        self.powered = False
        self._power_up_state()

    def _power_up_state(self) -> None:
        self.steps, self.alarm, self.check_mode = 0, False, False
        self.lines_seen = self.moves_started = 0
        self.hung, self._garbage_done = False, False
        self._soft_state()

    def _soft_state(self) -> None:
        self.move: Move | None = None
        self._blocked: Callable[[], None] | None = None
        self._rx = bytearray()
        self._line, self._comment = "", False
        self.motion_mode, self.feed_rate_deg_min, self.tool = gcode.MOTION_SEEK, 0.0, 0
        self.gc_position_deg = self.steps / self.settings["steps_per_deg0"]
        self.laser_modal, self.motor_modal = 0, 0
        self.lasers_on_since: dict[int, float | None] = dict.fromkeys((1, 2, 3, 4))
        self.motor_on = False
        self.auto_start = bool(self.settings["auto_start"])
        self._stall_s: float | None = None

    # -- what the camera and tests see -----------------------------------------------------------

    @property
    def steps_per_deg(self) -> float:
        return self.settings["steps_per_deg0"]

    def current_steps(self) -> int:
        with self._lock:
            return self.steps if self.move is None else self.move.steps_at(self.clock.monotonic())

    def laser_on(self, laser: int) -> bool:
        since = self.lasers_on_since.get(laser)
        return since is not None and self.clock.monotonic() - since < LASER_TIMEOUT_S

    def snapshot(self) -> BoardState:
        with self._lock:
            return BoardState(angle_deg=self.current_steps() / self.steps_per_deg,
                              lasers={n: self.laser_on(n) for n in (1, 2)}, motor_on=self.motor_on,
                              moving=self.move is not None and self.move.started_s is not None)

    @property
    def busy(self) -> bool:
        return self.move is not None and self.move.started_s is not None and not self.hung

    def remaining_s(self) -> float:
        with self._lock:
            if not self.busy or self.move is None or self.move.started_s is None:
                return 0.0
            end = self._stall_s if self._stall_s is not None else self.move.started_s + self.move.duration_s
            return max(0.0, end - self.clock.monotonic())

    # -- resets ---------------------------------------------------------------------------------

    def power_up(self) -> None:
        """The board reset by DTR when the port opened: everything but the EEPROM forgotten."""
        with self._lock:
            self.powered = True
            self._power_up_state()
            self._boot_messages()

    def _boot_messages(self) -> None:
        if not self.faults.no_banner:
            self._send(f"\r\n{self.faults.banner}\r\n")
        if self.alarm:
            self._send("['$H'|'$X' to unlock]\r\n")

    def soft_reset(self) -> None:
        """Ctrl-X (mc_reset): a move in progress is aborted into alarm; the position stays."""
        if self.move is not None and (self.move.started_s is not None or self.move.held):
            self.steps = self.current_steps()
            self.alarm = True
            self._send("ALARM: Abort during cycle\r\n")
        self._soft_state()
        self._boot_messages()

    # -- bytes in -------------------------------------------------------------------------------

    def feed(self, data: bytes) -> None:
        wire.debug("<- %r", data)
        with self._lock:
            for byte in data:
                if self.hung or self.dropped or not self.powered:
                    return
                if byte == 0x18:
                    self.soft_reset()
                elif byte == ord("?"):
                    self._send(self._status())
                elif byte == ord("!"):
                    self._hold()
                elif byte == ord("~"):
                    self._cycle_start()
                elif len(self._rx) < RX_BUFFER_BYTES:
                    self._rx.append(byte)
            self._drain()

    def tick(self) -> None:
        """Let the clock's time act: a move reaches its end (or the stall fault hangs the board)."""
        with self._lock:
            move = self.move
            if not self.busy or move is None or move.started_s is None:
                return
            now = self.clock.monotonic()
            if self._stall_s is not None and now >= self._stall_s:
                self.steps = move.steps_at(now)
                self.move, self._blocked, self.hung = None, None, True
                logger.info("simulated Horus board: hung mid-move (fault knob)")
                return
            if now < move.started_s + move.duration_s:
                return
            self.steps, self.move = move.target_steps, None
            self.clock.sleep(self.settings["idle_lock_ms"] / 1000.0)   # st_go_idle holds the axis
            done, self._blocked = self._blocked, None
            if done is not None:
                done()
            self._drain()

    def _drain(self) -> None:
        while self._rx and self._blocked is None and not self.hung and not self.dropped:
            c = self._rx.pop(0)
            if c in (0x0A, 0x0D):
                line, self._line, self._comment = self._line, "", False
                self._execute_line(line)
            elif self._comment:
                self._comment = c != ord(")")
            elif c <= 0x20 or c == ord("/"):
                continue
            elif c == ord("("):
                self._comment = True
            elif len(self._line) >= LINE_BUFFER_CHARS:
                self._send(gcode.status_line(gcode.OVERFLOW))
                self._line, self._comment = "", False
            else:
                self._line += chr(c).upper() if ord("a") <= c <= ord("z") else chr(c)

    # -- lines ----------------------------------------------------------------------------------

    def _send(self, text: str) -> None:
        if not text:
            return
        data = text.encode("latin-1")
        wire.debug("-> %r", data)
        self._write(data)

    def _execute_line(self, line: str) -> None:
        if not line:
            return   # STATUS_NONE: an empty line (the \n after a \r) is not answered
        self.lines_seen += 1
        f, n = self.faults, self.lines_seen
        if f.drop_after is not None and n > f.drop_after:
            self.dropped = True
            return
        if f.stop_answering_after is not None and n > f.stop_answering_after:
            self.hung = True
            return
        if f.garbage_at is not None and n >= f.garbage_at and not self._garbage_done:
            self._garbage_done = True
            self._write(bytes(self._rng.integers(128, 256, size=12, dtype=np.uint8)) + b"\r\n")
        if line[0] == "$":
            self._send(gcode.status_line(self._system(line)))
        elif self.alarm:
            self._send(gcode.status_line(gcode.ALARM_LOCK))
        else:
            self._gcode(line)

    def _gcode(self, line: str) -> None:
        status, block = gcode.parse_block(line, self.motion_mode, self.feed_rate_deg_min)
        if block is None:
            self._send(gcode.status_line(status))
            return
        self.feed_rate_deg_min = block.f_deg_s * 60.0
        self.tool = block.t
        if block.reset_position:
            self.steps, self.gc_position_deg = 0, 0.0
        self.motion_mode = block.motion
        if block.axis_command and block.x_deg is not None:
            if not self.check_mode:
                self._plan(block.x_deg, seek=block.motion == gcode.MOTION_SEEK)
            self.gc_position_deg = block.x_deg
        if self.move is not None:
            self._blocked = lambda: self._finish_line(block)   # protocol_buffer_synchronize
        else:
            self._finish_line(block)

    def _finish_line(self, block: gcode.Block) -> None:
        if block.program_flow == 1:
            self.auto_start = False   # M0: later moves wait for '~'
        if block.laser is not None:
            self.laser_modal = block.laser
        if not self.check_mode and 1 <= block.t <= 4:
            self._set_laser(block.t, bool(self.laser_modal))   # every line applies the laser mode to T
        if block.motor is not None:
            self.motor_modal = block.motor
        if self.motor_modal:
            self.motor_on = True
        else:
            self.motor_on = False
            self.clock.sleep(self.settings["idle_lock_ms"] / 1000.0)
        if block.ldr:
            self._send(f"{self._light(block.t)}\r\n")
        self._send(gcode.status_line(gcode.OK))
        if block.program_flow == 2:
            self.soft_reset()   # M2 ends the program with a reset

    def _set_laser(self, laser: int, on: bool) -> None:
        if on and not self.laser_on(laser):
            self.lasers_on_since[laser] = self.clock.monotonic()
        elif not on:
            self.lasers_on_since[laser] = None

    def _light(self, channel: int) -> int:
        lit = sum(self.laser_on(n) for n in (1, 2))
        return int(np.clip(210 + 260 * lit + 40 * channel + self._rng.normal(0, 3), 0, 1023))

    # -- motion ---------------------------------------------------------------------------------

    def _plan(self, target_deg: float, *, seek: bool) -> None:
        spd = self.steps_per_deg
        target = math.floor(abs(target_deg * spd) + 0.5) * (1 if target_deg >= 0 else -1)
        if target == self.steps:
            return   # a block of no steps is dropped
        max_rate = self.settings["max_rate0"] * 60.0
        feed = max_rate if seek else max(self.feed_rate_deg_min, 1.0)   # MINIMUM_FEED_RATE 1 deg/min
        self.move = Move(self.steps, target, spd, min(feed, max_rate) / 60.0, self.settings["acceleration0"],
                          started_s=self.clock.monotonic() if self.auto_start else None)
        self.moves_started += 1
        stall = self.faults.stall_at_move
        self._stall_s = None
        if stall is not None and self.moves_started == stall and self.move.started_s is not None:
            self._stall_s = self.move.started_s + self.move.duration_s / 2

    def _hold(self) -> None:
        if self.move is not None and self.move.started_s is not None:
            now = self.clock.monotonic()
            here = self.move.steps_at(now)
            self.move = Move(here, self.move.target_steps, self.move.steps_per_deg, self.move.speed_deg_s,
                              self.move.accel_deg_s2, started_s=None, held=True)
            self.steps = here

    def _cycle_start(self) -> None:
        if self.move is not None and self.move.started_s is None and not self.hung:
            self.move.started_s, self.move.held = self.clock.monotonic(), False
            self.auto_start = bool(self.settings["auto_start"])

    # -- reports --------------------------------------------------------------------------------

    def _state_name(self) -> str:
        if self.alarm:
            return "Alarm"
        if self.check_mode:
            return "Check"
        if self.move is None:
            return "Idle"
        if self.move.held:
            return "Hold"
        return "Run" if self.move.started_s is not None else "Queue"

    def _status(self) -> str:
        mask = int(self.settings["report_mask"])
        steps = self.current_steps()
        # current_position / steps_per_deg, in the AVR's 32-bit floats
        position = [float(np.float32(steps) / np.float32(self.steps_per_deg)), 0.0, 0.0]
        text = f"<{self._state_name()}"
        coords = ",".join(gcode.format_float(v, 3) for v in position)
        if mask & 1:
            text += ",MPos:" + coords
        if mask & 2:
            text += ",WPos:" + coords
        if mask & 4:
            text += f",Buf:{0 if self.move is None else 1}"
        if mask & 8:
            text += f",RX:{len(self._rx)}"
        return text + ">\r\n"

    def _system(self, line: str) -> int:
        """system_execute_line: ``$`` commands; returns the status code (data already sent)."""
        rest = line[1:]
        running = self.move is not None and self.move.started_s is not None
        if rest == "":
            self._send(gcode.HELP)
        elif rest[0] == "$":
            if rest != "$":
                return gcode.INVALID_STATEMENT
            if running or (self.move is not None and self.move.held):
                return gcode.NOT_IDLE
            self._send(gcode.settings_report(self.settings))
        elif rest[0] == "G":
            if rest != "G":
                return gcode.INVALID_STATEMENT
            names = {gcode.MOTION_SEEK: "G0", gcode.MOTION_LINEAR: "G1"}
            self._send(f"[{names[self.motion_mode]} G54 T{self.tool} F{gcode.format_float(self.feed_rate_deg_min, 0)}]\r\n")
        elif rest[0] == "C":
            if rest != "C":
                return gcode.INVALID_STATEMENT
            if self.check_mode:
                self.check_mode = False
                self.soft_reset()
                self._send("[Disabled]\r\n")
            elif self.alarm or self.move is not None:
                return gcode.NOT_IDLE
            else:
                self.check_mode = True
                self._send("[Enabled]\r\n")
        elif rest[0] == "X":
            if rest != "X":
                return gcode.INVALID_STATEMENT
            if self.alarm:
                self._send("[Caution: Unlocked]\r\n")
                self.alarm = False
        else:
            if self.move is not None:
                return gcode.NOT_IDLE
            return self._system_idle(rest)
        return gcode.OK

    def _system_idle(self, rest: str) -> int:
        zeros = ",".join(["0.000"] * 3)
        if rest == "#":
            for name in ("54", "55", "56", "57", "58", "59", "28", "30", "92"):
                self._send(f"[G{name}:{zeros}]\r\n")
            self._send(f"[TLO:0.000]\r\n[PRB:{zeros}]\r\n")
            return gcode.OK
        if rest[0] == "H":
            return gcode.OK if self.settings["homing"] else gcode.SETTING_DISABLED
        if rest == "I":
            self._send("[0.2:]\r\n")
            return gcode.OK
        if rest == "N":
            self._send("$N0=\r\n$N1=\r\n")
            return gcode.OK
        got = gcode.read_float(rest, 0)
        if got is None:
            return gcode.BAD_NUMBER
        parameter, at = got
        if at >= len(rest) or rest[at] != "=":
            return gcode.INVALID_STATEMENT
        value = gcode.read_float(rest, at + 1)
        if value is None:
            return gcode.BAD_NUMBER
        if value[1] != len(rest):
            return gcode.INVALID_STATEMENT
        return gcode.store_setting(self.settings, int(parameter) % 256, value[0])
