"""Golden bytes for the NextEngine-style protocol, written out by hand from PROTOCOL.md.

Both sides are held to the same literal bytes: the host codec
(``drivers.nextengine.protocol``) decodes and encodes them, and the simulated
firmware (``simulators.nextengine.device``, which has its own packer and
parser) produces and accepts them. Neither side is tested against the other.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from drivers.errors import ChecksumError, ProtocolError
from drivers.nextengine import constants as c
from drivers.nextengine import protocol as p
from simulators.clock import FakeClock
from simulators.nextengine import device as sim
from simulators.nextengine import frames

# CAPTURE_BEGIN: 8 views, macro, point blocks, capture id 0x01020304, start at 36.00°.
BEGIN_FRAME = bytes.fromhex(
    "4e585346"      # magic "NXSF"
    "01" "01"       # version 1, type CAPTURE_BEGIN
    "0000"          # sequence 0
    "ffff"          # no view
    "100e"          # angle 3600 (0.01°) = 36°
    "0000" "0000"   # width, height
    "0c000000"      # payload length 12
    "2c0b61ec"      # CRC-32 0xec610b2c over the 20 bytes above + payload
    "0800" "00" "02" "04030201" "100e" "0000")

# POINT_BLOCK, sequence 1, view 0 at 90.00°, from a 480 x 360 image: one point
# (1, -2, 0.5) mm, normal +z, pixel (3, 4).
POINT_FRAME = bytes.fromhex(
    "4e585346" "01" "03" "0100" "0000" "2823" "e001" "6801" "16000000" "e4376e5d"
    "0000803f" "000000c0" "0000003f"   # x y z float32
    "0000" "0000" "ff7f"               # normal int16 (0, 0, 32767)
    "0300" "0400")                     # row 3, col 4

IDENTIFY = bytes.fromhex(
    "4e585349" "01" "00" "0700" "6801" "e001" "6801" "0000") + b"NXS-1 SIMULATED\0"

CALIBRATION = bytes.fromhex(
    "00004843" "0000a041" "0000f041" "00000c42"   # 200 mm, 20°, 30 mm, 35°
    "e001" "6801" "e8030000" "0000000000000000")  # 480 x 360, 1000 nm units


def test_crc_is_ieee_crc32() -> None:
    assert zlib.crc32(b"123456789") == 0xCBF43926  # the standard check value


def test_decode_capture_begin() -> None:
    frame = p.decode_frame(BEGIN_FRAME)
    assert (frame.frame_type, frame.sequence, frame.view, frame.angle_deg) == (c.FRAME_CAPTURE_BEGIN, 0, 0xFFFF, 36.0)
    begin = p.decode_capture_begin(frame)
    assert begin == p.CaptureBegin(views=8, mode=0, content=2, capture_id=0x01020304, start_angle_deg=36.0)


def test_decode_point_block() -> None:
    frame = p.decode_frame(POINT_FRAME)
    assert (frame.view, frame.angle_deg, frame.width, frame.height) == (0, 90.0, 480, 360)
    points, normals, pixels = p.decode_point_block(frame)
    np.testing.assert_array_equal(points, [[1.0, -2.0, 0.5]])
    np.testing.assert_allclose(normals, [[0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(pixels, [[3, 4]])


def test_decode_control_replies() -> None:
    identity = p.decode_identity(IDENTIFY)
    assert identity == p.Identity((1, 0), 7, 360, 480, 360, "NXS-1 SIMULATED")
    cal = p.decode_calibration(CALIBRATION)
    assert (cal.distance_mm, cal.elevation_deg, cal.aim_height_mm, cal.fov_deg) == (200.0, 20.0, 30.0, 35.0)
    assert (cal.width_px, cal.height_px, cal.range_unit_mm) == (480, 360, pytest.approx(0.001))
    assert p.decode_turntable(bytes.fromhex("28230100")) == p.TurntableState(90.0, True)
    assert p.decode_status(bytes.fromhex("01000300080028 23".replace(" ", ""))) == p.Status(1, 0, 3, 8, 90.0)
    assert p.decode_mode(b"\x01") == "wide"
    assert p.decode_string(b"1.4.0-sim\0\0\0") == "1.4.0-sim"


def test_encode_requests() -> None:
    assert p.encode_start_capture(8, c.CONTENT_POINT_BLOCK, 0x01020304) == bytes.fromhex("0800020004030201")
    assert p.encode_angle(45.0) == 4500
    assert p.encode_angle(-90.0) == 27000
    assert p.encode_angle(359.999) == 0
    with pytest.raises(ValueError, match="views"):
        p.encode_start_capture(0, c.CONTENT_POINT_BLOCK, 1)


def test_range_image_follows_the_documented_pinhole() -> None:
    cal = p.decode_calibration(CALIBRATION)
    centre, dirs = cal.rays()
    # The camera: 200 mm from the aim point (0, 0, 30), 20° up, on the +x side.
    np.testing.assert_allclose(centre, [200 * np.cos(np.radians(20)), 0, 30 + 200 * np.sin(np.radians(20))])
    # Pixel rows/cols either side of the centre look symmetrically about the aim point.
    mid = 0.5 * (dirs[179, 239] + dirs[180, 240])
    np.testing.assert_allclose(mid / np.linalg.norm(mid), ([0, 0, 30] - centre) / 200.0, atol=1e-9)
    payload = np.zeros((360, 480), dtype="<u4")
    payload[10, 20] = 123456  # 123.456 mm
    frame = p.Frame(c.FRAME_RANGE_IMAGE, 1, 0, 0.0, 480, 360, payload.tobytes())
    points, pixels = p.decode_range_image(frame, cal)
    np.testing.assert_array_equal(pixels, [[10, 20]])
    np.testing.assert_allclose(points[0], centre + dirs[10, 20] * 123.456)


@pytest.mark.parametrize(("damage", "error", "text"), [
    (lambda b: b[:10], ProtocolError, "short frame: 10 bytes"),
    (lambda b: b[:-3], ProtocolError, "short frame: payload 9 of 12"),
    (lambda b: b + b"\0", ProtocolError, "longer than its header"),
    (lambda b: b"NXSG" + b[4:], ProtocolError, "magic"),
    (lambda b: b[:4] + b"\x02" + b[5:], ProtocolError, "version 2"),
    (lambda b: b[:30] + bytes([b[30] ^ 1]) + b[31:], ChecksumError, "CRC-32 mismatch"),
    (lambda b: b[:6] + b"\x01" + b[7:], ChecksumError, "CRC-32 mismatch"),
])
def test_damaged_frames_are_rejected(damage, error, text) -> None:
    with pytest.raises(error, match=text):
        p.decode_frame(damage(BEGIN_FRAME))


def test_bad_replies_are_rejected() -> None:
    with pytest.raises(ProtocolError, match="magic"):
        p.decode_identity(b"XXXX" + IDENTIFY[4:])
    with pytest.raises(ProtocolError, match="expected 32"):
        p.decode_calibration(CALIBRATION[:20])
    with pytest.raises(ProtocolError, match="unknown mode"):
        p.decode_mode(b"\x07")
    with pytest.raises(ProtocolError, match="whole number"):
        p.decode_point_block(p.Frame(c.FRAME_POINT_BLOCK, 1, 0, 0.0, 1, 1, b"\0" * 23))


# -- the simulated firmware, held to the same bytes -------------------------------------

def test_simulator_packs_the_same_frames() -> None:
    begin = frames.pack_frame(c.FRAME_CAPTURE_BEGIN, 0, c.NO_VIEW, 3600, 0, 0,
                       bytes.fromhex("080000020403020110 0e0000".replace(" ", "")))
    assert begin == BEGIN_FRAME
    block = frames.pack_point_block(np.array([[-2.0, -1.0, 0.5]]), np.array([[0.0, 0.0, 1.0]]),
                             np.array([[3, 4]]), angle_deg=90.0)
    # The turntable-frame point (-2, -1, 0.5) seen at 90° is (1, -2, 0.5) in the scanner frame.
    assert frames.pack_frame(c.FRAME_POINT_BLOCK, 1, 0, 9000, 480, 360, block) == POINT_FRAME


def test_simulator_answers_and_parses_literal_requests() -> None:
    import trimesh

    from simulators.workpiece import Workpiece

    device = sim.VirtualNextEngine(Workpiece.from_mesh(trimesh.creation.box(extents=[20, 20, 20])),
                                   clock=FakeClock())
    session = device.attach()
    assert device.control(session, 0xC1, 0x01, 0, 0, b"", 32, 1000) == IDENTIFY
    assert device.control(session, 0xC1, 0x04, 0, 0, b"", 32, 1000) == CALIBRATION
    assert device.control(session, 0xC1, 0x03, 0, 0, b"", 32, 1000) == b"NXS-SIM-0001".ljust(32, b"\0")
    # USB string descriptor 3 is the serial number, UTF-16LE.
    assert device.control(session, 0x80, 6, 0x0303, 0x0409, b"", 254, 1000) == \
        bytes([26, 3]) + "NXS-SIM-0001".encode("utf-16-le")
    device.control(session, 0x41, 0x20, 9000, 0, b"", 0, 1000)  # turn to 90°
    assert device.control(session, 0xC1, 0x21, 0, 0, b"", 4, 1000) == bytes.fromhex("28230000")
    device.control(session, 0x41, 0x30, 0, 0, bytes.fromhex("0200020004030201"), 0, 1000)
    first = device.bulk_read(session, 0x81, c.MAX_FRAME_BYTES, 1000)
    assert first[:12] == bytes.fromhex("4e585346" "01" "01" "0000" "ffff" "2823")
    assert first[24:] == bytes.fromhex("0200" "00" "02" "04030201" "2823" "0000")
    with pytest.raises(sim.DeviceSideError, match="bad or untimely"):
        device.control(session, 0x41, 0x30, 0, 0, bytes.fromhex("0200020004030201"), 0, 1000)
    with pytest.raises(sim.DeviceSideError, match="unknown IN request"):
        device.control(session, 0xC1, 0x7E, 0, 0, b"", 8, 1000)
