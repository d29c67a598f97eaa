"""The simulated camera: frames rendered on request, served on a Unix socket.

Wire format (``drivers/digitizer/PROTOCOL.md``, "Simulated camera"): the
client sends ``GRAB\\n``; the server answers a 24-byte header -- ``DGZF``,
then little-endian uint32 width, uint32 height, uint32 frame number, uint64
payload length -- and the payload, ``height * width`` bytes of 8-bit red
channel, row-major. Parsed and built here on its own, not with the driver's code.
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from drivers.digitizer.constants import CAMERA_GRAB, CAMERA_MAGIC
from drivers.unixserver import UnixServer

logger = logging.getLogger(__name__)

#: Renders the frame the camera sees right now: ``() -> (h, w) uint8``.
FrameSource = Callable[[], np.ndarray]
#: Clients served at once (a bench has one camera reader; tests a few).
CLIENTS = 8


class CameraServer:
    """Serve frames from ``source`` on a Unix socket at ``path``.

    Parameters
    ----------
    path : str or Path
    source : FrameSource
    stop_after_frames : int or None
        Fault knob: after this many frames, keep the connection but never
        answer again (a UVC camera whose stream stalled).
    """

    def __init__(self, path: str | Path, source: FrameSource, *, stop_after_frames: int | None = None) -> None:
        self.path = Path(path)
        self.source = source
        self.stop_after_frames = stop_after_frames
        self.frames_served = 0
        self._lock = threading.Lock()
        self._server = UnixServer(self.path, self._client, name="digitizer-camera", backlog=4,
                                  workers=CLIENTS)

    def start(self) -> CameraServer:
        self._server.start()
        return self

    def stop(self) -> None:
        self._server.stop()

    def __enter__(self) -> CameraServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _client(self, conn: socket.socket) -> None:
        # Blocking reads: stop() shuts the connection down, which ends them.
        buffer = b""
        while True:
            try:
                chunk = conn.recv(64)
            except OSError:
                return
            if not chunk:
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                if line + b"\n" != CAMERA_GRAB:
                    logger.warning("simulated camera: unknown request %r", line[:40])
                    return
                if not self._send_frame(conn):
                    return

    def _send_frame(self, conn: socket.socket) -> bool:
        with self._lock:
            if self.stop_after_frames is not None and self.frames_served >= self.stop_after_frames:
                return True  # stalled: swallow the request, answer nothing
            frame = np.ascontiguousarray(self.source(), dtype=np.uint8)
            self.frames_served += 1
            number = self.frames_served
        h, w = frame.shape
        header = CAMERA_MAGIC + struct.pack("<IIIQ", w, h, number, frame.nbytes)
        try:
            conn.sendall(header + frame.tobytes())
        except OSError:
            return False
        return True
