"""Cameras for the Digitizer-style scanner.

A :class:`Camera` gives 8-bit single-channel frames (the laser's colour
channel: red), ``(height, width)`` uint8. Two implementations:

- :class:`UvcCamera`: a real USB (UVC) camera through OpenCV's
  ``VideoCapture``, opened by device path (``/dev/v4l/by-id/...``).
- :class:`SocketCamera`: the simulator's camera on a Unix socket
  (``sim:///run/digitizer-camera.sock``).

:func:`camera_from_url` picks one from the ``camera`` setting.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import struct
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from drivers.digitizer.constants import CAMERA_GRAB, CAMERA_MAGIC
from drivers.errors import (
    CaptureError,
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    ProtocolError,
)

if TYPE_CHECKING:
    import cv2  # imported where used: OpenCV is only needed with a real camera

logger = logging.getLogger(__name__)

_HEADER = struct.Struct("<4sIIIQ")


@runtime_checkable
class Camera(Protocol):
    """A source of frames."""

    url: str

    def open(self) -> None: ...
    def close(self) -> None: ...
    def grab(self, timeout_s: float | None = None) -> np.ndarray:
        """The next frame taken after this call, ``(h, w)`` uint8."""
        ...


class SocketCamera:
    """The simulated camera, over a Unix stream socket.

    Parameters
    ----------
    url : str
        ``sim:///path/to/socket`` or the socket's path.
    timeout_s : float
        Default per-frame timeout.
    """

    def __init__(self, url: str, *, timeout_s: float = 5.0) -> None:
        self.url = url
        self.path = url[len("sim://"):] if url.startswith("sim://") else url
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None

    def open(self) -> None:
        if self._sock is not None:
            return
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.connect(self.path)
        except OSError as exc:
            sock.close()
            raise DeviceNotFoundError(f"{self.url}: no camera answers ({exc.strerror or exc})") from exc
        self._sock = sock

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    def __enter__(self) -> SocketCamera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def grab(self, timeout_s: float | None = None) -> np.ndarray:
        if self._sock is None:
            raise DeviceDisconnectedError(f"{self.url}: camera is not open")
        self._sock.settimeout(self.timeout_s if timeout_s is None else timeout_s)
        try:
            self._sock.sendall(CAMERA_GRAB)
            magic, width, height, _number, size = _HEADER.unpack(self._recv(_HEADER.size))
            if magic != CAMERA_MAGIC or size != width * height:
                self.close()  # the stream is out of step: start afresh on the next open
                raise ProtocolError(f"{self.url}: bad frame header {magic!r} {width}x{height} {size} bytes")
            data = self._recv(size)
        except TimeoutError as exc:
            # A frame may still arrive later and would be mistaken for the next one.
            self.close()
            raise DeviceTimeoutError(f"{self.url}: no frame within {self._timeout_text(timeout_s)}") from exc
        except (ConnectionError, OSError) as exc:
            self.close()
            raise DeviceDisconnectedError(f"{self.url}: camera went away ({exc})") from exc
        return np.frombuffer(data, dtype=np.uint8).reshape(height, width)

    def _timeout_text(self, timeout_s: float | None) -> str:
        return f"{self.timeout_s if timeout_s is None else timeout_s:g} s"

    def _recv(self, size: int) -> bytes:
        assert self._sock is not None
        chunks, got = [], 0
        while got < size:
            chunk = self._sock.recv(min(size - got, 1 << 20))
            if not chunk:
                raise ConnectionError("connection closed")
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)


class UvcCamera:
    """A USB camera through OpenCV (V4L2 on Linux).

    Parameters
    ----------
    device : str
        ``/dev/v4l/by-id/...`` or ``/dev/videoN``.
    width, height : int or None
        Requested capture size.
    flush_frames : int
        Frames read and dropped before the one returned: a UVC camera
        queues a few, taken before the laser switched.
    channel : int
        Colour channel of the laser in OpenCV's BGR order (2 = red).
    exposure : float or None
        Manual exposure in the V4L2 driver's ``exposure_absolute`` units (100 us);
        ``None`` leaves the camera's automatic exposure. A laser stripe wants a
        short one (Horus scans the Ciclop's C270 at a few ms), the chessboard a longer one.
    """

    def __init__(self, device: str, *, width: int | None = None, height: int | None = None,
                 flush_frames: int = 2, channel: int = 2, exposure: float | None = None) -> None:
        self.url = device
        self.width, self.height = width, height
        self.exposure = exposure
        self.flush_frames = flush_frames
        self.channel = channel
        self._cap: cv2.VideoCapture | None = None

    def open(self) -> None:
        if self._cap is not None:
            return
        import cv2

        cap = cv2.VideoCapture(self.url, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise DeviceNotFoundError(f"{self.url}: cannot open camera")
        if self.width and self.height:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cap = cap
        if self.exposure is not None:
            self.set_exposure(self.exposure)

    def set_exposure(self, exposure: float) -> None:
        """Manual exposure (V4L2 ``exposure_auto`` = 1, manual; then ``exposure_absolute``)."""
        import cv2

        if self._cap is None:
            raise DeviceDisconnectedError(f"{self.url}: camera is not open")
        self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)
        if not self._cap.set(cv2.CAP_PROP_EXPOSURE, float(exposure)):
            logger.warning("%s: the camera refused exposure %s", self.url, exposure)
        self.exposure = exposure

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def __enter__(self) -> UvcCamera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def grab(self, timeout_s: float | None = None) -> np.ndarray:
        # OpenCV's V4L2 backend blocks for its own timeout; timeout_s is advisory here.
        if self._cap is None:
            raise DeviceDisconnectedError(f"{self.url}: camera is not open")
        for _ in range(self.flush_frames):
            self._cap.grab()
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise CaptureError(f"{self.url}: camera delivered no frame")
        if frame.ndim == 3:
            frame = frame[:, :, self.channel]
        return np.ascontiguousarray(frame, dtype=np.uint8)


def camera_from_url(url: str, *, timeout_s: float = 5.0, width: int | None = None, height: int | None = None,
                    exposure: float | None = None) -> Camera:
    """``sim://...`` -> :class:`SocketCamera`; anything else is a V4L2 device path (or index)."""
    if url.startswith("sim://"):
        return SocketCamera(url, timeout_s=timeout_s)
    return UvcCamera(url, width=width, height=height, exposure=exposure)
