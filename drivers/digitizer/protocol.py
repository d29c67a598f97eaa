"""The DGZ firmware's line codec: commands to bytes, reply lines to values.

Pure functions, no I/O; ``PROTOCOL.md`` beside this file is the
specification. The simulator does not use this module (it parses on its
own), so the golden-byte tests check both against the same document.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from drivers.digitizer.constants import ERROR_CODES, LASERS, SOFT_RESET, STEPS_PER_REV_CHOICES
from drivers.errors import ProtocolError

__all__ = [
    "SOFT_RESET", "Banner", "Reply", "Status", "checksum", "encode_line", "format_number",
    "laser_command", "light_command", "move_command", "parse_banner", "parse_reply",
    "parse_settings", "parse_status", "setting_command", "speed_command",
]


def format_number(value: float) -> str:
    """Up to 3 decimals, no trailing zeros: ``90.0 -> "90"``, ``-12.5 -> "-12.5"``."""
    text = f"{float(value):.3f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def checksum(data: bytes) -> int:
    """XOR of every byte (RepRap/Marlin line checksum)."""
    value = 0
    for byte in data:
        value ^= byte
    return value


def encode_line(command: str, line_number: int | None = None) -> bytes:
    """One command as the bytes sent to the board.

    With ``line_number`` the line is ``N<n> <command>*<xor>\\n``.
    """
    body = command.strip().encode("ascii")
    if b"\n" in body or b"*" in body:
        raise ValueError(f"command may not contain newline or '*': {command!r}")
    if line_number is None:
        return body + b"\n"
    numbered = b"N%d " % line_number + body
    return numbered + b"*%d\n" % checksum(numbered)


# -- command builders -----------------------------------------------------------

def move_command(angle_deg: float) -> str:
    return f"G1 X{format_number(angle_deg)}"


def speed_command(speed_deg_s: float) -> str:
    if not speed_deg_s > 0:
        raise ValueError(f"speed must be positive, got {speed_deg_s}")
    return f"G1 F{format_number(speed_deg_s)}"


def laser_command(laser: int, on: bool) -> str:
    if laser not in LASERS:
        raise ValueError(f"unknown laser {laser} (lasers: {LASERS})")
    return f"M7{1 if on else 0} T{laser}"


def light_command(sensor: int) -> str:
    return f"M50 T{sensor}"


def setting_command(key: int, value: float) -> str:
    if key == 0 and int(value) not in STEPS_PER_REV_CHOICES:
        raise ValueError(f"steps per revolution must be one of {STEPS_PER_REV_CHOICES}, got {value}")
    return f"${key}={format_number(value)}"


# -- replies ----------------------------------------------------------------------

@dataclass(frozen=True)
class Reply:
    """One line from the board.

    ``kind`` is ``"ok"``, ``"error"`` (``code`` set), ``"resend"`` (``line``
    set), ``"banner"`` or ``"data"`` (``text`` holds the line).
    """

    kind: str
    text: str = ""
    code: int = 0
    line: int = 0

    @property
    def error_message(self) -> str:
        return ERROR_CODES.get(self.code, f"error {self.code}")


@dataclass(frozen=True)
class Banner:
    name: str
    version: tuple[int, int, int]

    @property
    def version_text(self) -> str:
        return ".".join(str(v) for v in self.version)


@dataclass(frozen=True)
class Status:
    running: bool
    angle_deg: float
    speed_deg_s: float
    motor_on: bool
    lasers: tuple[bool, ...]


_BANNER = re.compile(r"^(?P<name>[A-Za-z][\w-]*) (?P<ver>\d+\.\d+\.\d+) \['\$' for help\]$")
_ERROR = re.compile(r"^error:(\d+)$")
_RESEND = re.compile(r"^rs N(\d+)$")
_STATUS = re.compile(r"^<(Idle|Run),X:(-?\d+(?:\.\d+)?),F:(\d+(?:\.\d+)?),M:([01]),L:([01]+)>$")
_SETTING = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d+)?)")


def parse_reply(raw: bytes) -> Reply:
    """Classify one line (without caring for ``\\r\\n``).

    Raises
    ------
    ProtocolError
        Bytes that are not printable ASCII (line noise, a wrong baud rate).
    """
    try:
        text = raw.decode("ascii").strip("\r\n")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"non-ASCII bytes in reply {raw[:40]!r}") from exc
    if any(not (32 <= ord(ch) < 127) for ch in text):
        raise ProtocolError(f"control bytes in reply {raw[:40]!r}")
    text = text.strip()
    if text == "ok":
        return Reply("ok")
    if m := _ERROR.match(text):
        return Reply("error", text=text, code=int(m.group(1)))
    if m := _RESEND.match(text):
        return Reply("resend", text=text, line=int(m.group(1)))
    if _BANNER.match(text):
        return Reply("banner", text=text)
    return Reply("data", text=text)


def parse_banner(text: str) -> Banner:
    """``"DGZ 1.3.0 ['$' for help]"`` -> ``Banner("DGZ", (1, 3, 0))``."""
    m = _BANNER.match(text.strip())
    if not m:
        raise ProtocolError(f"not a firmware banner: {text[:60]!r}")
    major, minor, patch = (int(v) for v in m.group("ver").split("."))
    return Banner(m.group("name"), (major, minor, patch))


def parse_status(text: str) -> Status:
    """The ``?`` reply, e.g. ``<Idle,X:90.000,F:30.000,M:1,L:10>``."""
    m = _STATUS.match(text.strip())
    if not m:
        raise ProtocolError(f"not a status line: {text[:60]!r}")
    return Status(running=m.group(1) == "Run", angle_deg=float(m.group(2)), speed_deg_s=float(m.group(3)),
                  motor_on=m.group(4) == "1", lasers=tuple(c == "1" for c in m.group(5)))


def parse_settings(lines: list[str]) -> dict[int, float]:
    """``$$`` data lines (``$0=3200 (steps/rev)``) to ``{0: 3200.0}``."""
    settings: dict[int, float] = {}
    for line in lines:
        m = _SETTING.match(line.strip())
        if not m:
            raise ProtocolError(f"not a setting line: {line[:60]!r}")
        settings[int(m.group(1))] = float(m.group(2))
    return settings


def parse_light(text: str, sensor: int) -> int:
    """The ``M50 T<n>`` data line ``L<n>:<value>``."""
    m = re.match(rf"^L{sensor}:(\d+)$", text.strip())
    if not m:
        raise ProtocolError(f"not a light reading for sensor {sensor}: {text[:60]!r}")
    return int(m.group(1))
