"""The simulated NextEngine's bulk frames, packed on the device's side.

Its own packer: it shares only the numbers in :mod:`drivers.nextengine.constants`
with the driver, never the driver's codec, so the golden-byte tests keep both honest.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from drivers.nextengine import constants as c


def pack_frame(frame_type: int, sequence: int, view: int, angle_cdeg: int, width: int, height: int,
           payload: bytes) -> bytes:
    """Pack a frame: 20 header bytes, CRC-32 over them and the payload, then the payload."""
    head = struct.pack("<4sBBHHHHHI", c.FRAME_MAGIC, c.FRAME_VERSION, frame_type, sequence & 0xFFFF,
                       view, angle_cdeg, width, height, len(payload))
    crc = zlib.crc32(head + payload) & 0xFFFFFFFF
    return head + struct.pack("<I", crc) + payload


def pack_point_block(points: np.ndarray, normals: np.ndarray, pixels: np.ndarray, angle_deg: float) -> bytes:
    """Turntable-frame points to the scanner (room) frame, packed 22 bytes each."""
    a = np.radians(angle_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    record = np.zeros(len(points), dtype=[("xyz", "<f4", 3), ("normal", "<i2", 3),
                                          ("row", "<u2"), ("col", "<u2")])
    record["xyz"] = points @ rot.T
    record["normal"] = np.round(np.clip(normals @ rot.T, -1, 1) * c.NORMAL_SCALE)
    record["row"], record["col"] = pixels[:, 0], pixels[:, 1]
    return record.tobytes()
