"""The Horus 0.2 firmware's parsing and printing, rewritten from its C source.

Pure functions on one already-filtered line (spaces and comments gone,
upper case, as the firmware's main loop leaves it): :func:`parse_block`
does the firmware's word import and error checks (gcode.c steps 2 and 3),
:func:`format_float` is its ``printFloat``, :func:`settings_report` its
``$$`` print-out. Written on its own from the firmware, not from the
driver's codec, so the golden-byte tests hold both to the same bytes.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

# Status codes (report.h) and the messages report_status_message prints for them.
MESSAGES = {
    1: "Expected command letter", 2: "Bad number format", 3: "Invalid statement", 4: "Value < 0",
    5: "Setting disabled", 6: "Value < 3 usec", 7: "EEPROM read fail. Using defaults", 8: "Not idle",
    9: "Alarm lock", 10: "Homing not enabled", 11: "Line overflow", 20: "Unsupported command",
    21: "Modal group violation", 22: "Undefined feed rate",
}
OK, NONE = 0, 12
BAD_NUMBER, INVALID_STATEMENT, NEGATIVE, STEP_PULSE_MIN, NOT_IDLE = 2, 3, 4, 6, 8
ALARM_LOCK, OVERFLOW, SETTING_DISABLED = 9, 11, 5
UNSUPPORTED, MODAL_VIOLATION, UNDEFINED_FEED = 20, 21, 22
NOT_INTEGER, AXIS_CONFLICT, REPEATED = 23, 24, 25

MOTION_SEEK, MOTION_LINEAR = 0, 1
_MODAL_G1, _MODAL_M4 = 1, 8
_WORD_F, _WORD_T, _WORD_X = 0, 9, 10
_NUMBER = re.compile(r"[+-]?(\d*)(\.?)(\d*)")


def status_line(code: int) -> str:
    """What the firmware prints for a status code ("" for none)."""
    if code == NONE:
        return ""
    if code == OK:
        return "ok\r\n"
    return f"error: {MESSAGES.get(code, f'Invalid gcode ID:{code}')}\r\n"


def read_float(line: str, at: int) -> tuple[float, int] | None:
    """The firmware's ``read_float``: sign, digits, one point; no exponent. ``None`` without digits."""
    m = _NUMBER.match(line, at)
    if m is None or not (m.group(1) or m.group(3)):
        return None
    return float(m.group(0)), m.end()


def format_float(value: float, decimals: int) -> str:
    """``printFloat`` in the AVR's 32-bit floats: scaled, half added, truncated; ``12000.`` for 0 decimals."""
    n = np.float32(value)
    negative = bool(n < 0)
    n = np.float32(abs(n))
    left = decimals
    while left >= 2:
        n = np.float32(n * np.float32(100.0))
        left -= 2
    if left:
        n = np.float32(n * np.float32(10.0))
    scaled = int(np.float32(n + np.float32(0.5)))
    digits = str(scaled).rjust(decimals + 1, "0")
    whole, frac = digits[: len(digits) - decimals], digits[len(digits) - decimals:]
    return ("-" if negative else "") + whole + "." + frac


@dataclass
class Block:
    """One parsed line: what gcode.c's ``gc_block`` holds after its checks."""

    motion: int
    axis_command: bool = False
    reset_position: bool = False   # G50
    x_deg: float | None = None
    f_deg_s: float = 0.0
    f_given: bool = False
    t: int = 0
    program_flow: int = 0          # 1 M0 (pause), 2 M2 (end: the board resets)
    motor: int | None = None       # 1 M17, 0 M18; None keeps the modal state
    laser: int | None = None       # 1 M71, 0 M70; None keeps the modal state
    ldr: bool = False              # M50
    words: set[int] = field(default_factory=set)


def parse_block(line: str, motion_mode: int, feed_rate_deg_min: float) -> tuple[int, Block | None]:
    """gcode.c steps 2 and 3 for ``line``: ``(status, block)``; block is None on error."""
    block = Block(motion=motion_mode)
    command_words = 0
    word_bit = 0  # the firmware leaves it as the previous word set it (G50, M17... set none)
    at = 0
    while at < len(line):
        letter = line[at]
        if not "A" <= letter <= "Z":
            return 1, None
        got = read_float(line, at + 1)
        if got is None:
            return BAD_NUMBER, None
        value, at = got
        int_value = math.trunc(value) % 256 if abs(value) < 1e9 else 0
        mantissa = round(100 * (value - math.trunc(value)))
        if letter in "GM":
            if letter == "M" and mantissa > 0:
                return NOT_INTEGER, None
            status, word_bit = _command_word(letter, int_value, block, word_bit)
            if status:
                return status, None
            if letter == "G" and mantissa > 0:
                return NOT_INTEGER, None
            if command_words & (1 << word_bit):
                return MODAL_VIOLATION, None
            command_words |= 1 << word_bit
            continue
        if letter == "F":
            word_bit, block.f_deg_s, block.f_given = _WORD_F, value, True
        elif letter == "T":
            word_bit, block.t = _WORD_T, int_value
        elif letter == "X":
            word_bit, block.x_deg = _WORD_X, value
        else:
            return UNSUPPORTED, None
        if word_bit in block.words:
            return REPEATED, None
        if word_bit in (_WORD_F, _WORD_T) and value < 0:
            return NEGATIVE, None
        block.words.add(word_bit)
    return _check(block, feed_rate_deg_min)


def _command_word(letter: str, number: int, block: Block, word_bit: int) -> tuple[int, int]:
    if letter == "G":
        if number == 1:
            if block.axis_command:
                return AXIS_CONFLICT, word_bit
            block.axis_command, block.motion = True, MOTION_LINEAR
            return OK, _MODAL_G1
        if number == 50:
            block.reset_position = True
            return OK, word_bit
        return UNSUPPORTED, word_bit
    if number in (0, 2):
        block.program_flow = 1 if number == 0 else 2
        return OK, _MODAL_M4
    if number in (17, 18):
        block.motor = 1 if number == 17 else 0
    elif number == 50:
        block.ldr = True
    elif number in (70, 71):
        block.laser = 1 if number == 71 else 0
    else:
        return UNSUPPORTED, word_bit
    return OK, word_bit


def _check(block: Block, feed_rate_deg_min: float) -> tuple[int, Block | None]:
    if block.x_deg is not None:
        block.axis_command = True   # axis words alone move in the current motion mode
    if not block.f_given:
        block.f_deg_s = feed_rate_deg_min / 60.0   # the last feed rate, deg/min inside, deg/s in F
    if block.axis_command and block.motion == MOTION_LINEAR and block.f_deg_s == 0.0:
        return UNDEFINED_FEED, None
    if block.x_deg is None:
        block.axis_command = False
    return OK, block


# -- settings -------------------------------------------------------------------------------

def default_settings() -> dict[str, float]:
    """defaults.h, DEFAULTS_HORUS, as the firmware restores them into a blank EEPROM."""
    s: dict[str, float] = {"pulse_us": 10, "idle_lock_ms": 25, "step_invert": 0, "dir_invert": 6,
                           "invert_st_enable": 0, "invert_limits": 0, "invert_probe": 0, "report_mask": 3,
                           "junction_deviation": 0.02, "arc_tolerance": 0.002, "report_inches": 0,
                           "auto_start": 1, "soft_limits": 0, "hard_limits": 0, "homing": 0}
    for axis in range(3):
        s[f"steps_per_deg{axis}"] = 16 / 1.8
        s[f"max_rate{axis}"] = 180.0
        s[f"acceleration{axis}"] = 180.0
        s[f"max_travel{axis}"] = 1080.0
    return s


_AXIS_KEYS = ("steps_per_deg", "max_rate", "acceleration", "max_travel")
_AXIS_TEXT = (", step/deg", " max rate, deg/sec", " accel, deg/sec^2", " max travel, deg")
_FLAGS = {4: "invert_st_enable", 5: "invert_limits", 6: "invert_probe", 13: "report_inches",
          14: "auto_start", 22: "homing"}


def store_setting(s: dict[str, float], parameter: int, value: float) -> int:
    """``settings_store_global_setting``, quirks included (``$10`` falls through into ``$11``)."""
    if value < 0:
        return NEGATIVE
    if parameter >= 100:
        index, kind = parameter - 100, 0
        while kind < 4:
            if index < 3:
                s[f"{_AXIS_KEYS[kind]}{index}"] = value
                return OK
            kind += 1
            if index < 10 or kind == 4:
                return INVALID_STATEMENT
            index -= 10
        return INVALID_STATEMENT
    whole = math.trunc(value) % 256
    if parameter == 0:
        if whole < 3:
            return STEP_PULSE_MIN
        s["pulse_us"] = whole
    elif parameter in (1, 2, 3):
        s[("idle_lock_ms", "step_invert", "dir_invert")[parameter - 1]] = whole
    elif parameter in _FLAGS:
        s[_FLAGS[parameter]] = int(bool(whole))
        if parameter == 22 and not whole:
            s["soft_limits"] = 0
    elif parameter in (10, 11):
        if parameter == 10:
            s["report_mask"] = whole
        s["junction_deviation"] = value
    elif parameter == 12:
        s["arc_tolerance"] = value
    elif parameter == 20:
        if whole and not s["homing"]:
            return 10
        s["soft_limits"] = int(bool(whole))
    elif parameter in (23, 24, 25, 26, 27):
        pass   # homing settings: stored, never printed (the firmware has no homing switch)
    else:
        return INVALID_STATEMENT
    return OK


def _base2(n: float) -> str:
    # Settings are held as floats; a mask prints its low byte.
    return format(int(n) % 256, "08b")


def settings_report(s: dict[str, float]) -> str:
    """``$$``: report_grbl_settings, byte for byte (its lines as the firmware's source prints them)."""
    i = lambda key: str(int(s[key]))  # noqa: E731
    f = lambda key: format_float(s[key], 3)  # noqa: E731
    lines = [
        f"$0={i('pulse_us')} (step pulse, usec)",
        f"$1={i('idle_lock_ms')} (step idle delay, msec)",
        f"$2={i('step_invert')} (step port invert mask:{_base2(s['step_invert'])})",
        f"$3={i('dir_invert')} (dir port invert mask:{_base2(s['dir_invert'])})",
        f"$4={i('invert_st_enable')} (step enable invert, bool)",
        f"$5={i('invert_limits')} (limit pins invert, bool)",
        f"$6={i('invert_probe')} (probe pin invert, bool)",
        f"$10={i('report_mask')} (status report mask:{_base2(s['report_mask'])})",
        f"$11={f('junction_deviation')} (junction deviation, deg)",
        f"$12={f('arc_tolerance')} (arc tolerance, deg)",
        f"$13={i('report_inches')} (report inches, bool)",
        f"$14={i('auto_start')} (auto start, bool)",
        f"$20={i('soft_limits')} (soft limits, bool)",
        f"$21={i('hard_limits')} (hard limits, bool)",
        # The firmware's print-out of $23..$27 is commented out, which leaves $22 with $27's label.
        f"$22={i('homing')} (homing pull-off, mm)",
    ]
    for kind, key in enumerate(_AXIS_KEYS):
        for axis, name in enumerate("xyz"):
            lines.append(f"${100 + 10 * kind + axis}={f(f'{key}{axis}')} ({name}{_AXIS_TEXT[kind]})")
    return "".join(line + "\r\n" for line in lines)


HELP = ("$$ (view settings)\r\n$# (view # parameters)\r\n$G (view parser state)\r\n$I (view build info)\r\n"
        "$N (view startup blocks)\r\n$x=value (save setting)\r\n$Nx=line (save startup block)\r\n"
        "$C (check gcode mode)\r\n$X (kill alarm lock)\r\n~ (cycle start)\r\n! (feed hold)\r\n"
        "? (current status)\r\nctrl-x (reset)\r\n")
