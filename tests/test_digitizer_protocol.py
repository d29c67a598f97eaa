"""Golden bytes for the DGZ protocol (drivers/digitizer/PROTOCOL.md).

Both ends are checked against the same hand-written bytes: the driver's
codec here, and the simulator's firmware (which parses on its own) below.
The checksums were worked out from the spec: XOR of every byte before ``*``.
"""

from __future__ import annotations

import pytest

from drivers.digitizer import protocol
from drivers.errors import ProtocolError
from simulators.clock import FakeClock
from simulators.digitizer.firmware import Firmware, FirmwareFaults

# -- host codec ---------------------------------------------------------------------------

@pytest.mark.parametrize(("command", "number", "wire"), [
    ("M17", None, b"M17\n"),
    ("G1 X90", None, b"G1 X90\n"),
    ("M17", 1, b"N1 M17*20\n"),
    ("G1 X90", 2, b"N2 G1 X90*91\n"),
    ("M71 T1", 3, b"N3 M71 T1*83\n"),
    ("G1 X-12.5", 7, b"N7 G1 X-12.5*98\n"),
])
def test_encode_line(command: str, number: int | None, wire: bytes) -> None:
    assert protocol.encode_line(command, number) == wire


def test_command_builders() -> None:
    assert protocol.move_command(90.0) == "G1 X90"
    assert protocol.move_command(-12.5) == "G1 X-12.5"
    assert protocol.move_command(1.0 / 3.0) == "G1 X0.333"
    assert protocol.move_command(-0.0001) == "G1 X0"
    assert protocol.speed_command(30) == "G1 F30"
    assert protocol.laser_command(1, True) == "M71 T1"
    assert protocol.laser_command(2, False) == "M70 T2"
    assert protocol.light_command(1) == "M50 T1"
    assert protocol.setting_command(0, 6400) == "$0=6400"
    with pytest.raises(ValueError):
        protocol.setting_command(0, 1000)
    with pytest.raises(ValueError):
        protocol.laser_command(3, True)
    with pytest.raises(ValueError):
        protocol.encode_line("G1 X1*5")


@pytest.mark.parametrize(("wire", "kind", "extra"), [
    (b"ok\r\n", "ok", {}),
    (b"ok\n", "ok", {}),
    (b"error:4\r\n", "error", {"code": 4}),
    (b"rs N12\r\n", "resend", {"line": 12}),
    (b"DGZ 1.3.0 ['$' for help]\r\n", "banner", {}),
    (b"<Idle,X:90.000,F:30.000,M:1,L:10>\r\n", "data", {}),
])
def test_parse_reply(wire: bytes, kind: str, extra: dict[str, int]) -> None:
    reply = protocol.parse_reply(wire)
    assert reply.kind == kind
    for key, value in extra.items():
        assert getattr(reply, key) == value


def test_line_noise_is_a_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        protocol.parse_reply(b"\xaf\xc1\xe1\r\n")
    with pytest.raises(ProtocolError):
        protocol.parse_reply(b"o\x07k\r\n")


def test_parse_banner_status_settings_light() -> None:
    banner = protocol.parse_banner("DGZ 1.3.0 ['$' for help]")
    assert banner.name == "DGZ" and banner.version == (1, 3, 0)
    with pytest.raises(ProtocolError):
        protocol.parse_banner("Grbl 1.1h ['$' for help]")
    status = protocol.parse_status("<Run,X:-12.375,F:30.000,M:1,L:01>")
    assert status.running and status.angle_deg == -12.375 and status.speed_deg_s == 30.0
    assert status.motor_on and status.lasers == (False, True)
    assert protocol.parse_settings(["$0=3200 (steps/rev)", "$1=720.000 (max deg/s)"]) == {0: 3200.0, 1: 720.0}
    assert protocol.parse_light("L2:517", 2) == 517
    with pytest.raises(ProtocolError):
        protocol.parse_light("L1:517", 2)


# -- simulator firmware, same bytes -------------------------------------------------------------

def _firmware(**faults: object) -> tuple[Firmware, list[bytes]]:
    out: list[bytes] = []
    fw = Firmware(out.append, FirmwareFaults(**faults), clock=FakeClock())  # type: ignore[arg-type]
    fw.reset()
    return fw, out


def _exchange(fw: Firmware, out: list[bytes], wire: bytes) -> bytes:
    out.clear()
    fw.feed(wire)
    return b"".join(out)


def test_firmware_banner_and_soft_reset() -> None:
    fw, out = _firmware()
    assert b"".join(out) == b"\r\nDGZ 1.3.0 ['$' for help]\r\n"
    assert _exchange(fw, out, b"M17\n") == b"ok\r\n"
    assert _exchange(fw, out, b"M71 T2\n") == b"ok\r\n"
    assert _exchange(fw, out, b"\x18") == b"\r\nDGZ 1.3.0 ['$' for help]\r\n"
    state = fw.snapshot()
    assert not state.motor_on and not any(state.lasers.values())


def test_firmware_commands_golden_bytes() -> None:
    fw, out = _firmware()
    assert _exchange(fw, out, b"G1 X90\n") == b"error:4\r\n"          # motor off
    assert _exchange(fw, out, b"M17\n") == b"ok\r\n"
    assert _exchange(fw, out, b"G1 F30\n") == b"ok\r\n"
    assert _exchange(fw, out, b"G1 X90\n") == b"ok\r\n"
    assert isinstance(fw.clock, FakeClock) and fw.clock.slept_s == pytest.approx(3.0)                        # 90 deg at 30 deg/s
    assert _exchange(fw, out, b"M71 T1\n") == b"ok\r\n"
    assert _exchange(fw, out, b"?\n") == b"<Idle,X:90.000,F:30.000,M:1,L:10>\r\nok\r\n"
    assert _exchange(fw, out, b"G50\n") == b"ok\r\n"
    assert _exchange(fw, out, b"?\r\n") == b"<Idle,X:0.000,F:30.000,M:1,L:10>\r\nok\r\n"
    assert _exchange(fw, out, b"$$\n") == b"$0=3200 (steps/rev)\r\n$1=720.000 (max deg/s)\r\nok\r\n"
    assert _exchange(fw, out, b"$0=6400\n") == b"ok\r\n"
    assert _exchange(fw, out, b"$0=5000\n") == b"error:3\r\n"
    assert _exchange(fw, out, b"$9=1\n") == b"error:6\r\n"
    assert _exchange(fw, out, b"M71 T3\n") == b"error:5\r\n"
    assert _exchange(fw, out, b"M99\n") == b"error:1\r\n"
    assert _exchange(fw, out, b"G1 F0\n") == b"error:3\r\n"
    assert _exchange(fw, out, b"M70 T1\n") == b"ok\r\n"
    assert _exchange(fw, out, b"M18\n") == b"ok\r\n"
    assert _exchange(fw, out, b"M50 T1\n").startswith(b"L1:")


def test_firmware_quantises_to_steps() -> None:
    fw, out = _firmware()
    _exchange(fw, out, b"M17\n")
    # 3200 steps/rev: 0.1 deg is 0.889 steps -> 1 step = 0.1125 deg.
    assert _exchange(fw, out, b"G1 X0.1\n") == b"ok\r\n"
    assert _exchange(fw, out, b"?\n").startswith(b"<Idle,X:0.113,")


def test_firmware_line_numbers_and_resend() -> None:
    fw, out = _firmware()
    assert _exchange(fw, out, b"N1 M17*20\n") == b"ok\r\n"
    assert _exchange(fw, out, b"N1 M17*20\n") == b"ok\r\n"               # repeat: not executed twice
    assert _exchange(fw, out, b"N2 G1 X90*99\n") == b"rs N2\r\n"         # bad checksum
    assert _exchange(fw, out, b"N3 M71 T1*83\n") == b"rs N2\r\n"         # skipped a line
    assert _exchange(fw, out, b"N2 G1 X90*91\n") == b"ok\r\n"
    assert fw.snapshot().angle_deg == 90.0
    assert _exchange(fw, out, b"N3 M71 T1*83\n") == b"ok\r\n"
    assert fw.snapshot().lasers[1]


def test_firmware_checksum_fault_knob_asks_for_one_resend() -> None:
    fw, out = _firmware(checksum_error_at=2)
    assert _exchange(fw, out, b"N1 M17*20\n") == b"ok\r\n"
    assert _exchange(fw, out, b"N2 G1 X90*91\n") == b"rs N2\r\n"
    assert _exchange(fw, out, b"N2 G1 X90*91\n") == b"ok\r\n"
    assert fw.resends_requested == 1
