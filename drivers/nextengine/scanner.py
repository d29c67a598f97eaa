"""The NextEngine-style USB scanner driver.

::

    scanner = NextEngineScanner.from_config({"url": "sim:///run/nxs.sock", "views": 8})
    with scanner:
        scan = scanner.capture(progress=lambda done, total: ...)

The USB backend is injectable (``backend=``, handed to
``usb.core.find``): libusb for real units, :class:`~drivers.nextengine.backend.SocketBackend`
for a simulator in another process, any pyusb backend in tests. The code
above the backend is the same for all of them.

Every pyusb error is translated at this boundary (see
:func:`drivers.nextengine.usb_errors.translate`).
A capture that fails for any reason raises, closes the device and returns
nothing: the next :meth:`open` starts clean (abort, clear halt).
"""

from __future__ import annotations

import array
import errno
import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import usb.core
import usb.util

from drivers.base import DeviceIdentity, ProgressCallback, Scan
from drivers.config import Section, Setting
from drivers.errors import (
    CaptureError,
    DeviceError,
    DeviceNotFoundError,
    DriverConfigError,
    FirmwareError,
    ProtocolError,
)
from drivers.nextengine import constants as c
from drivers.nextengine import protocol as p
from drivers.nextengine.usb_errors import translate
from drivers.nextengine.views import (
    ANGLE_TOLERANCE_DEG,
    angle_gap,
    calibration_hash,
    merge_views,
    rot_z,
)

logger = logging.getLogger(__name__)
wire = logging.getLogger("drivers.nextengine.wire")

DEFAULT_TIMEOUT_MS = 5000
#: The ``[scanner]`` keys ``from_config`` reads (:mod:`drivers.config`); the constructor checks its
#: arguments against the same rows.
SETTINGS: tuple[Setting, ...] = (
    Setting("url", str, doc="sim:///path/to/socket or usb:0xVID:0xPID[:SERIAL]"),
    Setting("serial", str, None, "pick this unit when several are plugged in"),
    Setting("views", int, 8, "turntable steps per capture", minval=1, maxval=c.MAX_VIEWS),
    Setting("mode", str, "macro", "one of " + ", ".join(c.MODES), choices=tuple(c.MODES)),
    Setting("content", str, "points", "one of " + ", ".join(c.CONTENTS), choices=tuple(c.CONTENTS)),
    Setting("timeout_ms", int, DEFAULT_TIMEOUT_MS, "per USB transfer (a view's frame must arrive within it)",
            minval=10, maxval=600_000),
)
_SETTING = {s.name: s for s in SETTINGS}
_OWNER = "nextengine driver"


class NextEngineScanner:
    """A NextEngine-style turntable scanner on USB.

    Parameters
    ----------
    vendor_id, product_id : int
    serial : str, optional
        Pick this unit when several are plugged in.
    views : int
        Default turntable steps per capture.
    mode : ``"macro"`` or ``"wide"``
    content : ``"points"`` (point blocks with normals) or ``"range"`` (range images)
    timeout_ms : int
        Per USB transfer (a view's frame must arrive within it).
    backend : pyusb backend, optional
        Default: pyusb's own choice (libusb).
    url : str
        For messages: where the device was configured.
    """

    driver_name = "nextengine"
    settings_schema = SETTINGS

    def __init__(self, vendor_id: int = c.SIM_VENDOR_ID, product_id: int = c.SIM_PRODUCT_ID, *,
                 serial: str | None = None, views: int = 8, mode: str = "macro",
                 content: str = "points", timeout_ms: int = DEFAULT_TIMEOUT_MS,
                 backend: Any = None, url: str | None = None) -> None:
        for key, value in (("views", views), ("mode", mode), ("content", content), ("timeout_ms", timeout_ms)):
            _SETTING[key].check(value, _OWNER)
        self.vendor_id, self.product_id = vendor_id, product_id
        self.serial = serial
        self.views, self.mode, self.content, self.timeout_ms = views, mode, content, timeout_ms
        self.backend = backend
        self.url = url or f"usb:{vendor_id:#06x}:{product_id:#06x}"
        self.turntable_deg: float | None = None  # tracked on the host
        self._dev: Any = None
        self._identity: DeviceIdentity | None = None
        self._calibration: p.Calibration | None = None
        self._capture_id = int(time.time()) & 0xFFFF
        self._owns_backend = False  # a backend from_config made is closed with the scanner
        # One thread captures; another may close() or abort() it (daemon shutdown).
        self._lock = threading.RLock()
        self._abort_requested = threading.Event()

    # -- configuration -------------------------------------------------------------

    @classmethod
    def from_config(cls, settings: Mapping[str, Any]) -> NextEngineScanner:
        """Build from the ``[scanner]`` table (without ``driver``).

        ``url`` is ``sim:///path/to/socket`` (a simulator in another process)
        or ``usb:0xVID:0xPID`` (a real unit); ``serial``, ``views``, ``mode``,
        ``content``, ``timeout_ms`` are optional.

        Raises
        ------
        DriverConfigError
            Unknown key, bad value or malformed URL (names the key).
        """
        values = Section(settings, owner=_OWNER).read(SETTINGS)
        url = values.pop("url")
        options = {k: v for k, v in values.items() if v is not None}
        if url.startswith("sim://"):
            from drivers.nextengine.backend import SocketBackend

            path = url[len("sim://"):]
            if not path.startswith("/"):
                raise DriverConfigError("url", f"{url!r}: a sim:// URL needs an absolute socket path")
            scanner = cls(backend=SocketBackend(path), url=url, **options)
            scanner._owns_backend = True
            return scanner
        if url.startswith("usb:"):
            parts = url[4:].split(":")
            try:
                vid, pid = int(parts[0], 16), int(parts[1], 16)
            except (IndexError, ValueError):
                raise DriverConfigError("url", f"{url!r}: expected usb:0xVID:0xPID[:SERIAL]") from None
            if len(parts) > 2 and parts[2]:
                options.setdefault("serial", parts[2])
            return cls(vid, pid, url=url, **options)
        raise DriverConfigError("url", f"{url!r}: scheme must be sim:// or usb:")

    # -- life cycle --------------------------------------------------------------------

    def open(self) -> None:
        """Find the unit, claim its interface, reset any half-done capture, read its identity."""
        with self._lock:
            if self._dev is None:
                self._abort_requested.clear()
                self._open()

    def _open(self) -> None:
        try:
            found = usb.core.find(idVendor=self.vendor_id, idProduct=self.product_id,
                                  backend=self.backend, find_all=True)
            devices = list(found or [])
        except usb.core.NoBackendError as exc:
            raise DeviceNotFoundError(f"{self.url}: no USB backend available (is libusb installed?)") from exc
        except usb.core.USBError as exc:
            raise translate(exc, self.url, "enumerating") from exc
        if self.serial is not None:
            devices = [d for d in devices if self._serial_of(d) == self.serial]
        if not devices:
            which = f" with serial {self.serial}" if self.serial else ""
            raise DeviceNotFoundError(f"{self.url}: no scanner {self.vendor_id:04x}:{self.product_id:04x}{which}")
        dev = devices[0]
        try:
            dev.set_configuration(c.CONFIGURATION_VALUE)
            usb.util.claim_interface(dev, c.INTERFACE_NUMBER)
            self._dev = dev
            # A previous session may have died mid-capture: stop it and clear any stall.
            self._out(c.REQ_ABORT)
            dev.clear_halt(c.EP_FRAMES_IN)
            identity = p.decode_identity(self._in(c.REQ_IDENTIFY, c.IDENTIFY_LENGTH))
            if identity.protocol[0] != c.PROTOCOL_MAJOR:
                raise FirmwareError(f"{self.url}: protocol {identity.protocol[0]}.{identity.protocol[1]}, "
                                    f"this driver speaks {c.PROTOCOL_MAJOR}.x")
            firmware = p.decode_string(self._in(c.REQ_FIRMWARE, c.STRING_LENGTH), "firmware reply")
            serial = p.decode_string(self._in(c.REQ_SERIAL, c.STRING_LENGTH), "serial reply")
            self.turntable_deg = p.decode_turntable(self._in(c.REQ_GET_TURNTABLE, c.TURNTABLE_LENGTH)).position_deg
        except usb.core.USBError as exc:
            self._dispose()
            raise translate(exc, self.url, "opening", self.timeout_ms) from exc
        except DeviceError:
            self._dispose()
            raise
        self._identity = DeviceIdentity(driver=self.driver_name, model=identity.model, serial=serial,
                                        firmware=firmware, profile=self.mode)
        logger.info("%s: opened %s serial %s firmware %s", self.url, identity.model, serial, firmware)

    def close(self) -> None:
        """Release the device; safe to call any number of times, even after a failure.

        From another thread during a capture: the capture stops after the
        frame it is reading (raising :class:`CaptureError`), the unit is told
        to abort (motor and laser off), then the device is released.
        """
        self._abort_requested.set()
        with self._lock:
            if self._dev is None:
                return
            try:
                self._out(c.REQ_ABORT, timeout_ms=min(self.timeout_ms, 500))
            except (usb.core.USBError, DeviceError):
                pass  # gone or silent: nothing to stop
            self._dispose()

    def abort(self) -> None:
        """Ask a capture running in another thread to stop; it raises CaptureError and closes."""
        self._abort_requested.set()

    def _dispose(self) -> None:
        dev, self._dev = self._dev, None
        self._calibration = None
        if dev is not None:
            try:
                usb.util.release_interface(dev, c.INTERFACE_NUMBER)
            except usb.core.USBError:
                pass
            usb.util.dispose_resources(dev)
        if self._owns_backend:
            self.backend.close()

    def __enter__(self) -> NextEngineScanner:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- queries ---------------------------------------------------------------------------

    def identify(self) -> DeviceIdentity:
        """Model, serial and firmware of the open unit (``profile`` is the mode)."""
        self._require_open()
        assert self._identity is not None
        return self._identity

    def move_turntable(self, angle_deg: float) -> float:
        """Turn to ``angle_deg``; returns the position the unit reports afterwards."""
        self._require_open()
        try:
            self._out(c.REQ_SET_TURNTABLE, p.encode_angle(angle_deg))
            state = p.decode_turntable(self._in(c.REQ_GET_TURNTABLE, c.TURNTABLE_LENGTH))
        except usb.core.USBError as exc:
            self._dispose()
            raise translate(exc, self.url, "turning the table", self.timeout_ms) from exc
        self.turntable_deg = state.position_deg
        return state.position_deg

    # -- capture -----------------------------------------------------------------------------

    def capture(self, views: int | None = None, progress: ProgressCallback | None = None, *,
                mode: str | None = None) -> Scan:
        """Scan a full turn in ``views`` steps and merge the views in the turntable frame.

        Raises
        ------
        DeviceTimeoutError, DeviceDisconnectedError, ProtocolError, ChecksumError, CaptureError
            Whatever went wrong; the device is then closed and no partial scan returned.
        """
        views = self.views if views is None else views
        mode = self.mode if mode is None else mode
        _SETTING["views"].check(views, _OWNER)
        _SETTING["mode"].check(mode, _OWNER)
        with self._lock:
            self._require_open()
            try:
                return self._capture(views, mode, progress)
            except usb.core.USBError as exc:
                self.close()
                raise translate(exc, self.url, "capturing", self.timeout_ms) from exc
            except DeviceError as exc:
                logger.warning("%s: capture abandoned: %s", self.url, exc)
                self.close()
                raise
            except BaseException:
                self.close()  # e.g. the progress callback raised: still stop the unit
                raise

    def _capture(self, views: int, mode: str, progress: ProgressCallback | None) -> Scan:
        started_s = time.time()
        self._out(c.REQ_SET_MODE, c.MODES[mode])
        calibration = p.decode_calibration(self._in(c.REQ_CALIBRATION, c.CALIBRATION_LENGTH))
        self._capture_id = (self._capture_id + 1) & 0xFFFFFFFF
        content = c.CONTENTS[self.content]
        self._out(c.REQ_START_CAPTURE, data=p.encode_start_capture(views, content, self._capture_id))
        begin = p.decode_capture_begin(self._frame(expect_sequence=0))
        if (begin.views, begin.content, begin.capture_id) != (views, content, self._capture_id):
            raise ProtocolError(f"{self.url}: capture began with {begin.views} views, content "
                                f"{begin.content}, id {begin.capture_id}; asked for {views}, {content}, "
                                f"{self._capture_id}")
        clouds: list[tuple[np.ndarray, np.ndarray | None]] = []
        sensors: list[np.ndarray] = []
        angles: list[float] = []
        camera_mm, _ = calibration.rays()
        for k in range(views):
            frame = self._frame(expect_sequence=k + 1)
            if frame.view != k:
                raise ProtocolError(f"{self.url}: frame for view {frame.view}, expected view {k}")
            expected = (begin.start_angle_deg + 360.0 * k / views) % 360.0
            if angle_gap(frame.angle_deg, expected) > ANGLE_TOLERANCE_DEG:
                raise ProtocolError(f"{self.url}: view {k} taken at {frame.angle_deg:.2f}°, "
                                    f"expected {expected:.2f}°")
            if content == c.CONTENT_POINT_BLOCK:
                points, normals, _ = p.decode_point_block(frame)
            else:
                points, _ = p.decode_range_image(frame, calibration)
                normals = None
            # The host assembles views: scanner (room) frame -> turntable frame by the angle.
            rot = rot_z(-frame.angle_deg)
            clouds.append((points @ rot.T, None if normals is None else normals @ rot.T))
            sensors.append(np.broadcast_to(rot @ camera_mm, points.shape))
            angles.append(frame.angle_deg)
            self.turntable_deg = frame.angle_deg
            if progress is not None:
                progress(k + 1, views)
            if self._abort_requested.is_set():
                raise CaptureError(f"{self.url}: capture aborted by the host after view {k + 1} of {views}")
        end = p.decode_capture_end(self._frame(expect_sequence=views + 1))
        total = sum(len(pts) for pts, _ in clouds)
        if end.views != views or end.status != 0 or end.total_points != total:
            raise CaptureError(f"{self.url}: capture ended with status {end.status}, {end.views} views, "
                               f"{end.total_points} points; received {views} views, {total} points")
        finished_s = time.time()
        cloud = merge_views(clouds, sensors, normals=content == c.CONTENT_POINT_BLOCK)
        assert self._identity is not None
        identity = DeviceIdentity(driver=self.driver_name, model=self._identity.model,
                                  serial=self._identity.serial, firmware=self._identity.firmware,
                                  profile=mode, calibration_hash=calibration_hash(calibration))
        logger.info("%s: captured %d views, %d points in %.2f s", self.url, views, len(cloud.points),
                    finished_s - started_s)
        return Scan(cloud=cloud, identity=identity, mode=mode, views=views, started_s=started_s,
                    finished_s=finished_s, units="mm",
                    meta={"angles_deg": angles, "capture_id": self._capture_id, "content": self.content,
                          "url": self.url, "calibration": calibration.__dict__})

    # -- transfers ---------------------------------------------------------------------------

    def _frame(self, expect_sequence: int) -> p.Frame:
        buffer = array.array("B", bytes(c.MAX_FRAME_BYTES))
        count = self._dev.read(c.EP_FRAMES_IN, buffer, self.timeout_ms)
        data = buffer[:count].tobytes()
        wire.debug("bulk IN %#04x: %d bytes %s", c.EP_FRAMES_IN, count, data[:c.FRAME_HEADER_LENGTH].hex())
        frame = p.decode_frame(data)
        if frame.sequence != expect_sequence:
            raise ProtocolError(f"{self.url}: frame sequence {frame.sequence}, expected {expect_sequence}")
        return frame

    def _in(self, request: int, length: int) -> bytes:
        try:
            reply = bytes(self._dev.ctrl_transfer(c.VENDOR_IN, request, 0, c.INTERFACE_NUMBER, length,
                                                  self.timeout_ms))
        except usb.core.USBError as exc:
            raise self._refused(exc, request) from exc
        wire.debug("ctrl IN  %#04x: %s", request, reply.hex())
        return reply

    def _out(self, request: int, value: int = 0, data: bytes = b"", timeout_ms: int | None = None) -> None:
        wire.debug("ctrl OUT %#04x value %d: %s", request, value, data.hex())
        try:
            self._dev.ctrl_transfer(c.VENDOR_OUT, request, value, c.INTERFACE_NUMBER, data or None,
                                    self.timeout_ms if timeout_ms is None else timeout_ms)
        except usb.core.USBError as exc:
            raise self._refused(exc, request) from exc

    def _refused(self, exc: usb.core.USBError, request: int) -> Exception:
        """A stalled control request is a refusal; other failures pass on to translate."""
        if exc.errno == errno.EPIPE and not isinstance(exc, usb.core.USBTimeoutError):
            return ProtocolError(f"{self.url}: device refused request {request:#04x}")
        return exc

    def _require_open(self) -> None:
        if self._dev is None:
            raise DeviceError(f"{self.url}: scanner is not open (call open() first)")

    def _serial_of(self, dev: Any) -> str | None:
        try:
            return usb.util.get_string(dev, dev.iSerialNumber)
        except (usb.core.USBError, ValueError):
            return None


