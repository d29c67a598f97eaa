"""The host's codec for the NextEngine-style protocol: bytes <-> typed values.

Everything here is pure (no USB): replies of control requests and bulk
frames are decoded from ``bytes``, requests encoded to ``bytes``. Every
malformed input raises :class:`drivers.errors.ProtocolError` (a failed CRC
:class:`drivers.errors.ChecksumError`) with a one-line message. The layouts
are documented in ``PROTOCOL.md`` beside this file.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

from drivers.errors import ChecksumError, ProtocolError
from drivers.nextengine import constants as c

_HEADER = struct.Struct("<4sBBHHHHHII")
_IDENTIFY = struct.Struct("<4sBBHHHHH16s")
_CALIBRATION = struct.Struct("<ffffHHI8x")
_TURNTABLE = struct.Struct("<HBx")
_STATUS = struct.Struct("<BBHHH")
_START = struct.Struct("<HBxI")
_BEGIN = struct.Struct("<HBBIHxx")
_END = struct.Struct("<HBxII")
_POINT = np.dtype([("xyz", "<f4", 3), ("normal", "<i2", 3), ("row", "<u2"), ("col", "<u2")])
assert _HEADER.size == c.FRAME_HEADER_LENGTH and _POINT.itemsize == c.POINT_RECORD_LENGTH


@dataclass(frozen=True)
class Identity:
    """The ``REQ_IDENTIFY`` block."""

    protocol: tuple[int, int]
    capabilities: int
    max_views: int
    width_px: int
    height_px: int
    model: str


@dataclass(frozen=True)
class Calibration:
    """The sensor's pinhole geometry in the scanner frame (``REQ_CALIBRATION``)."""

    distance_mm: float
    elevation_deg: float
    aim_height_mm: float
    fov_deg: float
    width_px: int
    height_px: int
    range_unit_mm: float

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera centre ``(3,)`` and unit ray direction per pixel ``(h, w, 3)``, scanner frame."""
        el = np.radians(self.elevation_deg)
        aim = np.array([0.0, 0.0, self.aim_height_mm])
        centre = aim + self.distance_mm * np.array([np.cos(el), 0.0, np.sin(el)])
        forward = (aim - centre) / np.linalg.norm(aim - centre)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        half_w = np.tan(np.radians(self.fov_deg) / 2)
        half_h = half_w * self.height_px / self.width_px
        s = (np.arange(self.width_px) + 0.5) / self.width_px * 2 - 1
        t = 1 - (np.arange(self.height_px) + 0.5) / self.height_px * 2
        dirs = forward + s[None, :, None] * half_w * right + t[:, None, None] * half_h * up
        return centre, dirs / np.linalg.norm(dirs, axis=2, keepdims=True)


@dataclass(frozen=True)
class TurntableState:
    position_deg: float
    moving: bool


@dataclass(frozen=True)
class Status:
    state: int
    error: int
    views_done: int
    views_total: int
    position_deg: float


@dataclass(frozen=True)
class Frame:
    """One bulk frame, header checked and CRC verified."""

    frame_type: int
    sequence: int
    view: int
    angle_deg: float
    width: int
    height: int
    payload: bytes


@dataclass(frozen=True)
class CaptureBegin:
    views: int
    mode: int
    content: int
    capture_id: int
    start_angle_deg: float


@dataclass(frozen=True)
class CaptureEnd:
    views: int
    status: int
    capture_id: int
    total_points: int


# -- control replies ------------------------------------------------------------

def decode_identity(data: bytes) -> Identity:
    """Decode the 32-byte ``REQ_IDENTIFY`` reply."""
    _need(data, _IDENTIFY.size, "identify reply")
    magic, major, minor, caps, max_views, width, height, _, model = _IDENTIFY.unpack_from(data)
    if magic != c.IDENTIFY_MAGIC:
        raise ProtocolError(f"identify reply has magic {magic!r}, expected {c.IDENTIFY_MAGIC!r}")
    return Identity((major, minor), caps, max_views, width, height, _text(model))


def decode_string(data: bytes, what: str = "string reply") -> str:
    """Decode a NUL-padded ASCII reply (firmware version, serial number)."""
    try:
        text = bytes(data).split(b"\0", 1)[0].decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{what} is not ASCII: {bytes(data)[:16].hex()}") from exc
    if not text:
        raise ProtocolError(f"{what} is empty")
    return text


def decode_calibration(data: bytes) -> Calibration:
    """Decode the 32-byte ``REQ_CALIBRATION`` reply."""
    _need(data, _CALIBRATION.size, "calibration reply")
    distance, elevation, aim, fov, width, height, unit_nm = _CALIBRATION.unpack_from(data)
    values = np.array([distance, elevation, aim, fov])
    if not np.isfinite(values).all() or distance <= 0 or not 0 < fov < 170 or width < 2 \
            or height < 2 or unit_nm == 0:
        raise ProtocolError(f"calibration reply out of range ({bytes(data[:24]).hex()})")
    return Calibration(float(distance), float(elevation), float(aim), float(fov), width, height,
                       unit_nm * 1e-6)


def decode_mode(data: bytes) -> str:
    """Decode the 1-byte ``REQ_GET_MODE`` reply to ``"macro"`` or ``"wide"``."""
    _need(data, c.MODE_LENGTH, "mode reply")
    for name, code in c.MODES.items():
        if code == data[0]:
            return name
    raise ProtocolError(f"unknown mode code {data[0]}")


def decode_turntable(data: bytes) -> TurntableState:
    """Decode the 4-byte ``REQ_GET_TURNTABLE`` reply."""
    _need(data, _TURNTABLE.size, "turntable reply")
    cdeg, moving = _TURNTABLE.unpack_from(data)
    return TurntableState(_angle(cdeg), bool(moving))


def decode_status(data: bytes) -> Status:
    """Decode the 8-byte ``REQ_STATUS`` reply."""
    _need(data, _STATUS.size, "status reply")
    state, error, done, total, cdeg = _STATUS.unpack_from(data)
    return Status(state, error, done, total, _angle(cdeg))


def encode_start_capture(views: int, content: int, capture_id: int) -> bytes:
    """The 8-byte data stage of ``REQ_START_CAPTURE``."""
    if not 1 <= views <= c.MAX_VIEWS:
        raise ValueError(f"views must be in 1..{c.MAX_VIEWS}, got {views}")
    if content not in c.CONTENTS.values():
        raise ValueError(f"unknown content code {content}")
    return _START.pack(views, content, capture_id & 0xFFFFFFFF)


def encode_angle(angle_deg: float) -> int:
    """A turntable angle as the ``wValue`` of ``REQ_SET_TURNTABLE`` (0.01° units)."""
    return round(float(angle_deg) % 360.0 * c.CENTIDEGREES_PER_DEGREE) % 36000


# -- frames -----------------------------------------------------------------------

def decode_frame(data: bytes) -> Frame:
    """Check and split one bulk transfer into a :class:`Frame`.

    Raises
    ------
    ProtocolError
        Too short for a header, wrong magic or version, or fewer/more bytes
        than the header's payload length ("short frame").
    ChecksumError
        The CRC-32 over header and payload does not match.
    """
    data = bytes(data)
    if len(data) < c.FRAME_HEADER_LENGTH:
        raise ProtocolError(f"short frame: {len(data)} bytes, a header alone is {c.FRAME_HEADER_LENGTH}")
    magic, version, ftype, seq, view, cdeg, width, height, length, crc = _HEADER.unpack_from(data)
    if magic != c.FRAME_MAGIC:
        raise ProtocolError(f"frame has magic {magic!r}, expected {c.FRAME_MAGIC!r}")
    if version != c.FRAME_VERSION:
        raise ProtocolError(f"frame version {version}, this driver speaks {c.FRAME_VERSION}")
    payload = data[c.FRAME_HEADER_LENGTH:]
    if len(payload) < length:
        raise ProtocolError(f"short frame: payload {len(payload)} of {length} bytes (sequence {seq})")
    if len(payload) > length:
        raise ProtocolError(f"frame longer than its header says: {len(payload)} > {length} bytes")
    actual = zlib.crc32(data[:20] + payload) & 0xFFFFFFFF
    if actual != crc:
        raise ChecksumError(f"frame CRC-32 mismatch (sequence {seq}): got {crc:08x}, computed {actual:08x}")
    return Frame(ftype, seq, view, _angle(cdeg), width, height, payload)


def decode_capture_begin(frame: Frame) -> CaptureBegin:
    _expect(frame, c.FRAME_CAPTURE_BEGIN, _BEGIN.size)
    views, mode, content, capture_id, cdeg = _BEGIN.unpack(frame.payload)
    return CaptureBegin(views, mode, content, capture_id, _angle(cdeg))


def decode_capture_end(frame: Frame) -> CaptureEnd:
    _expect(frame, c.FRAME_CAPTURE_END, _END.size)
    views, status, capture_id, total = _END.unpack(frame.payload)
    return CaptureEnd(views, status, capture_id, total)


def decode_range_image(frame: Frame, calibration: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(m, 3)`` (scanner frame, mm) and pixels ``(m, 2)`` (row, col) of a range frame.

    The payload is ``width * height`` little-endian uint32 ranges along each
    pixel's ray, in ``calibration.range_unit_mm``; 0 means no return.
    """
    if frame.frame_type != c.FRAME_RANGE_IMAGE:
        raise ProtocolError(f"expected a range image frame, got type {frame.frame_type:#04x}")
    if (frame.width, frame.height) != (calibration.width_px, calibration.height_px):
        raise ProtocolError(f"range image is {frame.width} x {frame.height}, calibration says "
                            f"{calibration.width_px} x {calibration.height_px}")
    if len(frame.payload) != 4 * frame.width * frame.height:
        raise ProtocolError(f"range image payload {len(frame.payload)} bytes for "
                            f"{frame.width} x {frame.height} pixels")
    counts = np.frombuffer(frame.payload, dtype="<u4").reshape(frame.height, frame.width)
    rows, cols = np.nonzero(counts)
    centre, dirs = calibration.rays()
    ranges = counts[rows, cols].astype(np.float64) * calibration.range_unit_mm
    points = centre + dirs[rows, cols] * ranges[:, None]
    return points, np.column_stack([rows, cols]).astype(np.int32)


def decode_point_block(frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points ``(m, 3)``, unit normals ``(m, 3)`` (scanner frame) and pixels ``(m, 2)``."""
    if frame.frame_type != c.FRAME_POINT_BLOCK:
        raise ProtocolError(f"expected a point block frame, got type {frame.frame_type:#04x}")
    if len(frame.payload) % c.POINT_RECORD_LENGTH:
        raise ProtocolError(f"point block payload {len(frame.payload)} bytes is not a whole "
                            f"number of {c.POINT_RECORD_LENGTH}-byte points")
    records = np.frombuffer(frame.payload, dtype=_POINT)
    points = records["xyz"].astype(np.float64)
    if not np.isfinite(points).all():
        raise ProtocolError("point block holds non-finite coordinates")
    normals = records["normal"].astype(np.float64) / c.NORMAL_SCALE
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    if len(normals) and not (length > 0.5).all():
        raise ProtocolError("point block holds zero-length normals")
    pixels = np.column_stack([records["row"], records["col"]]).astype(np.int32)
    return points, normals / np.where(length > 0, length, 1.0), pixels


def _expect(frame: Frame, frame_type: int, length: int) -> None:
    if frame.frame_type != frame_type:
        raise ProtocolError(f"expected frame type {frame_type:#04x}, got {frame.frame_type:#04x}")
    if len(frame.payload) != length:
        raise ProtocolError(f"frame type {frame_type:#04x} payload is {len(frame.payload)} bytes, "
                            f"expected {length}")


def _need(data: bytes, length: int, what: str) -> None:
    if len(data) < length:
        raise ProtocolError(f"{what} is {len(data)} bytes, expected {length}")


def _angle(cdeg: int) -> float:
    return cdeg / c.CENTIDEGREES_PER_DEGREE


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace")
