"""Golden bytes for the Horus 0.2 link (drivers/ciclop/PROTOCOL.md), written by hand from the firmware's source.

Both ends are held to the same bytes: the driver's codec, and the
simulator's firmware (which parses on its own; an AST check below keeps it
from importing the driver). Times run on a FakeClock.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from drivers.ciclop import protocol
from drivers.ciclop.board import move_time_s, round_half_away
from drivers.errors import ProtocolError
from simulators.ciclop.firmware import HorusFaults, HorusFirmware
from simulators.clock import FakeClock

ROOT = Path(__file__).resolve().parents[1]
BANNER = b"\r\nHorus 0.2 ['$' for help]\r\n"
IDLE_0 = b"<Idle,MPos:0.000,0.000,0.000,WPos:0.000,0.000,0.000>\r\n"
SETTINGS = (b"$0=10 (step pulse, usec)\r\n$1=25 (step idle delay, msec)\r\n"
            b"$2=0 (step port invert mask:00000000)\r\n$3=6 (dir port invert mask:00000110)\r\n"
            b"$4=0 (step enable invert, bool)\r\n$5=0 (limit pins invert, bool)\r\n"
            b"$6=0 (probe pin invert, bool)\r\n$10=3 (status report mask:00000011)\r\n"
            b"$11=0.020 (junction deviation, deg)\r\n$12=0.002 (arc tolerance, deg)\r\n"
            b"$13=0 (report inches, bool)\r\n$14=1 (auto start, bool)\r\n$20=0 (soft limits, bool)\r\n"
            b"$21=0 (hard limits, bool)\r\n$22=0 (homing pull-off, mm)\r\n"
            b"$100=8.889 (x, step/deg)\r\n$101=8.889 (y, step/deg)\r\n$102=8.889 (z, step/deg)\r\n"
            b"$110=180.000 (x max rate, deg/sec)\r\n$111=180.000 (y max rate, deg/sec)\r\n"
            b"$112=180.000 (z max rate, deg/sec)\r\n$120=180.000 (x accel, deg/sec^2)\r\n"
            b"$121=180.000 (y accel, deg/sec^2)\r\n$122=180.000 (z accel, deg/sec^2)\r\n"
            b"$130=1080.000 (x max travel, deg)\r\n$131=1080.000 (y max travel, deg)\r\n"
            b"$132=1080.000 (z max travel, deg)\r\nok\r\n")


# -- host codec ----------------------------------------------------------------------------------

def test_commands_are_sent_as_horus_sends_them() -> None:
    assert protocol.encode_line(protocol.speed_command(200)) == b"G1F200\r\n"
    assert protocol.encode_line(protocol.move_command(90.0)) == b"G1X90\r\n"
    assert protocol.move_command(0.1125) == "G1X0.1125"
    assert protocol.move_command(-12.5) == "G1X-12.5"
    assert protocol.move_command(-0.00001) == "G1X0"
    assert protocol.laser_command(1, True) == "M71T1"
    assert protocol.laser_command(2, False) == "M70T2"
    assert protocol.light_command(1) == "M50T1"
    assert protocol.setting_command(120, 200) == "$120=200"
    with pytest.raises(ValueError):
        protocol.laser_command(5, True)
    with pytest.raises(ValueError):
        protocol.speed_command(0)


@pytest.mark.parametrize(("wire", "kind", "code"), [
    (b"ok\r\n", "ok", 0),
    (b"error: Unsupported command\r\n", "error", 20),
    (b"error: Undefined feed rate\r\n", "error", 22),
    (b"error: Invalid gcode ID:25\r\n", "error", 25),
    (b"error: Alarm lock\r\n", "error", 9),
    (b"error:22\r\n", "error", 22),                     # later Grbl's numbered form
    (b"ALARM: Abort during cycle\r\n", "alarm", 0),
    (b"Horus 0.2 ['$' for help]\r\n", "banner", 0),
    (b"['$H'|'$X' to unlock]\r\n", "feedback", 0),
    (b"<Run,MPos:12.375,0.000,0.000,WPos:12.375,0.000,0.000>\r\n", "status", 0),
    (b"512\r\n", "data", 0),
])
def test_parse_reply(wire: bytes, kind: str, code: int) -> None:
    reply = protocol.parse_reply(wire)
    assert (reply.kind, reply.code) == (kind, code)


def test_parse_values() -> None:
    status = protocol.parse_status("<Run,MPos:12.375,0.000,0.000,WPos:12.375,0.000,0.000>")
    assert status.state == "Run" and status.running and status.machine_deg == 12.375
    assert protocol.parse_status("<Idle,MPos:-0.113,0.000,0.000>").machine_deg == -0.113
    with pytest.raises(ProtocolError, match="without MPos"):
        protocol.parse_status("<Idle,WPos:1.000,0.000,0.000>")
    assert protocol.parse_banner("Horus 0.2 ['$' for help]") == protocol.Banner("Horus", "0.2")
    assert protocol.parse_light("512") == 512
    with pytest.raises(ProtocolError):
        protocol.parse_light("L1:120")     # the DGZ form is not Horus's
    settings = protocol.parse_settings(SETTINGS.decode().splitlines()[:-1])
    assert settings[100] == 8.889 and settings[110] == 180.0 and settings[120] == 180.0 and settings[3] == 6
    with pytest.raises(ProtocolError):
        protocol.parse_reply(b"\xfe\xa1ok\r\n")


def test_host_step_and_time_arithmetic() -> None:
    assert round_half_away(0.5) == 1 and round_half_away(-0.5) == -1 and round_half_away(88.89) == 89
    assert move_time_s(90.0, 180.0, 180.0) == pytest.approx(2 * 0.5**0.5)   # a triangle
    assert move_time_s(180.0, 90.0, 180.0) == pytest.approx(2.5)            # a trapezoid: 2 + 0.5


# -- the simulated firmware, on the same bytes ------------------------------------------------------

def _firmware(**faults: object) -> tuple[HorusFirmware, bytearray, FakeClock]:
    out = bytearray()
    clock = FakeClock()
    fw = HorusFirmware(out.extend, HorusFaults(**faults), clock)  # type: ignore[arg-type]
    fw.power_up()
    return fw, out, clock


def _say(fw: HorusFirmware, out: bytearray, data: bytes) -> bytes:
    out.clear()
    fw.feed(data)
    return bytes(out)


def _finish(fw: HorusFirmware, clock: FakeClock, out: bytearray) -> bytes:
    out.clear()
    while fw.busy:
        clock.advance(fw.remaining_s())
        fw.tick()
    return bytes(out)


def test_banner_at_power_up_and_settings() -> None:
    fw, out, _ = _firmware()
    assert bytes(out) == BANNER
    assert _say(fw, out, b"$$\r\n") == SETTINGS
    assert _say(fw, out, b"?") == IDLE_0                       # real-time: no ok, no line end needed
    assert _say(fw, out, b"\r\n") == b""                        # an empty line is not answered
    assert _say(fw, out, b"$I\r\n") == b"[0.2:]\r\nok\r\n"


@pytest.mark.parametrize(("line", "reply"), [
    (b"G1F200\r\n", b"ok\r\n"),
    (b"g1 f200\n", b"ok\r\n"),                                   # case and spaces do not matter
    (b"G1X90\r\n", b"error: Undefined feed rate\r\n"),          # no feed rate since power-up
    (b"M99\r\n", b"error: Unsupported command\r\n"),
    (b"Y10\r\n", b"error: Unsupported command\r\n"),
    (b"N1M17\r\n", b"error: Unsupported command\r\n"),          # no line numbers in this dialect
    (b"G0X10\r\n", b"error: Unsupported command\r\n"),
    (b"G1.5\r\n", b"error: Invalid gcode ID:23\r\n"),
    (b"G1G1\r\n", b"error: Invalid gcode ID:24\r\n"),
    (b"G1F5F6\r\n", b"error: Invalid gcode ID:25\r\n"),
    (b"G1F-5\r\n", b"error: Value < 0\r\n"),
    (b"G1Fx\r\n", b"error: Bad number format\r\n"),
    (b"1G1\r\n", b"error: Expected command letter\r\n"),
    (b"$0=2\r\n", b"error: Value < 3 usec\r\n"),
    (b"$1=-1\r\n", b"error: Value < 0\r\n"),
    (b"$103=1\r\n", b"error: Invalid statement\r\n"),
    (b"$120\r\n", b"error: Invalid statement\r\n"),
    (b"$H\r\n", b"error: Setting disabled\r\n"),
    (b"M17\r\n", b"ok\r\n"),
    (b"M71T1\r\n", b"ok\r\n"),
])
def test_firmware_replies(line: bytes, reply: bytes) -> None:
    fw, out, _ = _firmware()
    assert _say(fw, out, line) == reply


def test_light_sensor_answers_the_bare_value_and_applies_the_laser_mode() -> None:
    fw, out, _ = _firmware()
    assert re.fullmatch(rb"\d{1,4}\r\nok\r\n", _say(fw, out, b"M50T1\r\n"))
    _say(fw, out, b"M71T1\r\n")
    assert fw.snapshot().lasers == {1: True, 2: False}
    _say(fw, out, b"M50T2\r\n")   # the modal laser state (on) reaches laser 2 too: the firmware's way
    assert fw.snapshot().lasers == {1: True, 2: True}
    _say(fw, out, b"M70T1\r\n")
    _say(fw, out, b"M70T2\r\n")
    assert fw.snapshot().lasers == {1: False, 2: False}


def test_moves_answer_when_finished_with_acceleration() -> None:
    fw, out, clock = _firmware()
    assert _say(fw, out, b"G1F200\r\n") == b"ok\r\n"           # 200 deg/s, capped to $110 = 180
    assert _say(fw, out, b"G1X90\r\n") == b""                  # no ok while the table turns
    assert _say(fw, out, b"?") == b"<Run,MPos:0.000,0.000,0.000,WPos:0.000,0.000,0.000>\r\n"
    assert _say(fw, out, b"M71T1\r\n") == b""                  # read, but waits its turn
    clock.advance(0.5**0.5)                                    # the top of the triangle: half way
    fw.tick()
    assert _say(fw, out, b"?") == b"<Run,MPos:45.000,0.000,0.000,WPos:45.000,0.000,0.000>\r\n"
    clock.advance(0.5**0.5 - 0.001)
    fw.tick()
    assert bytes(out) == b"<Run,MPos:45.000,0.000,0.000,WPos:45.000,0.000,0.000>\r\n"   # nothing new yet
    before = clock.slept_s
    assert _finish(fw, clock, out) == b"ok\r\nok\r\n"          # the move's ok, then the queued line's
    # $1 = 25 ms three times: the hold at the move's end, then each line ends by disabling the
    # stepper (motor mode M18 since power-up), which holds it first.
    assert clock.slept_s - before == pytest.approx(0.075)
    assert _say(fw, out, b"?") == b"<Idle,MPos:90.000,0.000,0.000,WPos:90.000,0.000,0.000>\r\n"
    assert fw.snapshot().lasers[1]


def test_trapezoid_timing_and_acceleration_setting() -> None:
    fw, out, clock = _firmware()
    assert _say(fw, out, b"$120=180\r\n") == b"ok\r\n"
    _say(fw, out, b"G1F90\r\n")
    start = clock.monotonic()
    _say(fw, out, b"G1X180\r\n")
    assert _finish(fw, clock, out) == b"ok\r\n"
    # 2 s cruise + 2 x 0.25 s ramps, then the 25 ms holds at the move's end and the line's (M18 mode)
    assert clock.monotonic() - start == pytest.approx(2.5 + 0.05)
    assert _say(fw, out, b"$120=720\r\n$$\r\n").startswith(b"ok\r\n$0=10")
    assert b"$120=720.000 (x accel, deg/sec^2)\r\n" in bytes(out)


def test_angles_are_quantised_to_whole_steps() -> None:
    fw, out, clock = _firmware()
    _say(fw, out, b"G1F180\r\n")
    for line, mpos in ((b"G1X0.1\r\n", b"0.113"), (b"G1X-0.06\r\n", b"-0.113"), (b"G1X45\r\n", b"45.000"),
                       (b"G1X360\r\n", b"360.000"), (b"G1X0.05\r\n", b"0.000")):
        _say(fw, out, line)
        _finish(fw, clock, out)
        assert _say(fw, out, b"?").startswith(b"<Idle,MPos:" + mpos + b","), line
    assert fw.steps == 0


def test_comments_and_overflow() -> None:
    fw, out, clock = _firmware()
    _say(fw, out, b"G1F180\r\n")
    _say(fw, out, b"G1(turn)X4(degrees)5\r\n")
    assert _finish(fw, clock, out) == b"ok\r\n" and fw.steps == 400
    long = b"M" + b"1" * 85 + b"\r\n"
    assert _say(fw, out, long).startswith(b"error: Line overflow\r\n")


def test_soft_reset_mid_move_is_an_alarm_that_keeps_the_position() -> None:
    fw, out, clock = _firmware()
    _say(fw, out, b"G1F180\r\nG1X90\r\n")
    clock.advance(0.5**0.5)
    fw.tick()
    assert _say(fw, out, b"\x18") == b"ALARM: Abort during cycle\r\n" + BANNER + b"['$H'|'$X' to unlock]\r\n"
    assert _say(fw, out, b"G1X0\r\n") == b"error: Alarm lock\r\n"
    assert _say(fw, out, b"?") == b"<Alarm,MPos:45.000,0.000,0.000,WPos:45.000,0.000,0.000>\r\n"
    assert _say(fw, out, b"$X\r\n") == b"[Caution: Unlocked]\r\nok\r\n"
    assert _say(fw, out, b"G1X0\r\n") == b"error: Undefined feed rate\r\n"   # the reset forgot F
    assert _say(fw, out, b"\x18") == BANNER                                  # idle: just the banner
    assert fw.steps == 400


def test_g50_zeroes_and_power_up_forgets() -> None:
    fw, out, clock = _firmware()
    _say(fw, out, b"G1F180\r\nG1X45\r\n")
    _finish(fw, clock, out)
    assert _say(fw, out, b"G50\r\n") == b"ok\r\n"
    assert _say(fw, out, b"?") == IDLE_0
    _say(fw, out, b"G1X10\r\n")
    _finish(fw, clock, out)
    out.clear()
    fw.power_up()
    assert bytes(out) == BANNER and fw.steps == 0


def test_lasers_switch_themselves_off_after_255_s() -> None:
    fw, out, clock = _firmware()
    _say(fw, out, b"M71T2\r\n")
    clock.advance(254.0)
    assert fw.snapshot().lasers[2]
    clock.advance(2.0)
    assert not fw.snapshot().lasers[2]


def test_status_mask_and_the_10_11_fall_through() -> None:
    fw, out, _ = _firmware()
    assert _say(fw, out, b"$10=1\r\n") == b"ok\r\n"
    assert _say(fw, out, b"?") == b"<Idle,MPos:0.000,0.000,0.000>\r\n"
    assert b"$11=1.000 (junction deviation, deg)" in _say(fw, out, b"$$\r\n")   # the missing break


def test_feed_hold_and_resume() -> None:
    fw, out, clock = _firmware()
    _say(fw, out, b"G1F180\r\nG1X90\r\n")
    clock.advance(0.5**0.5)
    fw.tick()
    _say(fw, out, b"!")
    clock.advance(10.0)
    fw.tick()
    assert _say(fw, out, b"?").startswith(b"<Hold,MPos:45.000,")
    _say(fw, out, b"~")
    assert _finish(fw, clock, out) == b"ok\r\n" and fw.steps == 800


def test_fault_knobs() -> None:
    fw, out, _ = _firmware(no_banner=True)
    assert bytes(out) == b""
    fw, out, clock = _firmware(stall_at_move=1)
    _say(fw, out, b"G1F180\r\nG1X90\r\n")
    assert _finish(fw, clock, out) == b"" and fw.hung
    assert _say(fw, out, b"?") == b""                                        # nothing answers any more
    fw, out, _ = _firmware(garbage_at=2)
    assert _say(fw, out, b"M17\r\n") == b"ok\r\n"
    reply = _say(fw, out, b"M18\r\n")
    assert reply.endswith(b"\r\nok\r\n") and any(b >= 0x80 for b in reply)
    fw, out, _ = _firmware(drop_after=1)
    _say(fw, out, b"M17\r\nM18\r\n")
    assert fw.dropped


def test_simulator_does_not_import_the_drivers_codec() -> None:
    for path in sorted((ROOT / "simulators" / "ciclop").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for name in names:
                assert not name.startswith(("drivers.ciclop.protocol", "drivers.ciclop.board")), (path, name)
