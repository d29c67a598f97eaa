"""The Horus 0.2 firmware's line codec: commands to bytes, reply lines to values.

Pure functions, no I/O; ``PROTOCOL.md`` beside this file is the
specification, written from the firmware's source. Commands go out as
Horus's own host sends them: no spaces (``G1X90``, ``M71T1``), ``\\r\\n``
at the end. The simulator does not use this module (it parses on its own),
so the golden-byte tests check both against the same document.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from drivers.ciclop.constants import BOARD_LASERS, ERROR_TEXTS, GCODE_ERRORS
from drivers.errors import ProtocolError

__all__ = [
    "Banner", "Reply", "Status", "encode_line", "format_number", "laser_command", "light_command",
    "move_command", "parse_banner", "parse_light", "parse_reply", "parse_settings", "parse_status",
    "setting_command", "speed_command",
]

_CODE_OF_TEXT = {text: code for code, text in ERROR_TEXTS.items()}


def format_number(value: float, decimals: int = 4) -> str:
    """Up to ``decimals`` decimals, no trailing zeros: ``90.0 -> "90"``, ``0.1125 -> "0.1125"``.

    The firmware reads at most 8 significant digits (``read_float``), which 4
    decimals of any angle the table turns to stay within.
    """
    text = f"{float(value):.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def encode_line(command: str) -> bytes:
    """One command as sent: ASCII, ``\\r\\n`` as Horus sends it (the ``\\n`` makes an empty line: no reply)."""
    body = command.strip().encode("ascii")
    if b"\n" in body or b"\r" in body:
        raise ValueError(f"command may not contain a line break: {command!r}")
    return body + b"\r\n"


# -- command builders -----------------------------------------------------------------------

def move_command(angle_deg: float) -> str:
    """``G1X<deg>``: turn to the absolute angle (the feed rate must have been set)."""
    return f"G1X{format_number(angle_deg)}"


def speed_command(speed_deg_s: float) -> str:
    """``G1F<deg/s>``: the firmware takes F in degrees per second (it multiplies by 60 inside)."""
    if not speed_deg_s > 0:
        raise ValueError(f"speed must be positive, got {speed_deg_s}")
    return f"G1F{format_number(speed_deg_s, 3)}"


def laser_command(laser: int, on: bool) -> str:
    if laser not in BOARD_LASERS:
        raise ValueError(f"unknown laser {laser} (the board has {BOARD_LASERS})")
    return f"M7{1 if on else 0}T{laser}"


def light_command(sensor: int) -> str:
    """``M50T<n>``: read ADC channel n; the bare value comes back before ``ok``."""
    if not 0 <= sensor <= 7:
        raise ValueError(f"light sensor must be an ADC channel 0..7, got {sensor}")
    return f"M50T{sensor}"


def setting_command(key: int, value: float) -> str:
    """``$<key>=<value>`` (e.g. ``$120=200``: acceleration in deg/s^2). Written to the board's EEPROM."""
    if value < 0:
        raise ValueError(f"settings cannot be negative, got {value}")
    return f"${key}={format_number(value, 3)}"


# -- replies ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Reply:
    """One line from the board.

    ``kind`` is ``"ok"``, ``"error"`` (``code`` set, ``text`` the message),
    ``"alarm"``, ``"banner"``, ``"feedback"`` (``[...]``), ``"status"``
    (``<...>``) or ``"data"`` (anything else: ``$$`` lines, a light reading).
    """

    kind: str
    text: str = ""
    code: int = 0

    @property
    def error_message(self) -> str:
        return ERROR_TEXTS.get(self.code) or GCODE_ERRORS.get(self.code, f"error {self.code}")


@dataclass(frozen=True)
class Banner:
    name: str
    version_text: str


@dataclass(frozen=True)
class Status:
    """A ``?`` report: the machine state and the X axis (the table) in degrees."""

    state: str
    machine_deg: float
    work_deg: float | None

    @property
    def running(self) -> bool:
        return self.state in ("Run", "Hold", "Queue")


_BANNER = re.compile(r"^(?P<name>[A-Za-z][\w-]*) (?P<ver>\d+(?:\.\d+)+[a-z]?) \['\$' for help\]$")
_ERROR_CODE = re.compile(r"^error:\s*(\d+)$")
_ERROR_ID = re.compile(r"^error: Invalid gcode ID:(\d+)$")
_STATUS = re.compile(r"^<(?P<state>[A-Za-z]+)(?P<fields>(?:,[^<>]*)?)>$")
_SETTING = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d+)?)")
_NUMBER = r"-?\d+(?:\.\d+)?"


def _decode(raw: bytes) -> str:
    try:
        text = raw.decode("ascii").strip("\r\n")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"non-ASCII bytes in reply {raw[:40]!r}") from exc
    if any(not (32 <= ord(ch) < 127) for ch in text):
        raise ProtocolError(f"control bytes in reply {raw[:40]!r}")
    return text.strip()


def parse_reply(raw: bytes) -> Reply:
    """Classify one line (without caring for ``\\r\\n``).

    Horus 0.2 prints errors as text (``error: Unsupported command``, or
    ``error: Invalid gcode ID:25`` for the rest); ``error:<n>`` (later Grbl)
    is read too.

    Raises
    ------
    ProtocolError
        Bytes that are not printable ASCII (line noise, a wrong baud rate).
    """
    text = _decode(raw)
    if text == "ok":
        return Reply("ok")
    if text.startswith("error:"):
        if m := (_ERROR_ID.match(text) or _ERROR_CODE.match(text)):
            return Reply("error", text=text, code=int(m.group(1)))
        message = text[len("error:"):].strip()
        return Reply("error", text=text, code=_CODE_OF_TEXT.get(message, 0))
    if text.startswith("ALARM"):
        return Reply("alarm", text=text)
    if _BANNER.match(text):
        return Reply("banner", text=text)
    if text.startswith("[") and text.endswith("]"):
        return Reply("feedback", text=text)
    if _STATUS.match(text):
        return Reply("status", text=text)
    return Reply("data", text=text)


def parse_banner(text: str) -> Banner:
    """``"Horus 0.2 ['$' for help]"`` -> ``Banner("Horus", "0.2")``."""
    m = _BANNER.match(text.strip())
    if not m:
        raise ProtocolError(f"not a firmware banner: {text[:60]!r}")
    return Banner(m.group("name"), m.group("ver"))


def parse_status(text: str) -> Status:
    """``<Idle,MPos:90.000,0.000,0.000,WPos:90.000,0.000,0.000>`` -> the state and X in degrees.

    The firmware's ``$10`` mask decides which fields are there; without
    ``MPos`` the position is unknown (``ProtocolError``).
    """
    m = _STATUS.match(text.strip())
    if not m:
        raise ProtocolError(f"not a status report: {text[:60]!r}")
    fields = m.group("fields")
    mpos = re.search(rf"MPos:({_NUMBER})", fields)
    wpos = re.search(rf"WPos:({_NUMBER})", fields)
    if mpos is None:
        raise ProtocolError(f"status report without MPos (is $10 set to hide it?): {text[:60]!r}")
    return Status(state=m.group("state"), machine_deg=float(mpos.group(1)),
                  work_deg=float(wpos.group(1)) if wpos else None)


def parse_settings(lines: list[str]) -> dict[int, float]:
    """``$$`` data lines (``$100=8.889 (x, step/deg)``) to ``{100: 8.889}``."""
    settings: dict[int, float] = {}
    for line in lines:
        m = _SETTING.match(line.strip())
        if not m:
            raise ProtocolError(f"not a setting line: {line[:60]!r}")
        settings[int(m.group(1))] = float(m.group(2))
    return settings


def parse_light(text: str) -> int:
    """The ``M50T<n>`` data line: the bare ADC value, 0..1023."""
    stripped = text.strip()
    if not stripped.isdigit() or int(stripped) > 1023:
        raise ProtocolError(f"not a light reading: {text[:60]!r}")
    return int(stripped)
