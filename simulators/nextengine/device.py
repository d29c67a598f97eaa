"""The simulated NextEngine-style scanner: the device's side of the protocol.

:class:`VirtualNextEngine` is the firmware: it answers control requests and
produces bulk frames from a :class:`~simulators.physics.TurntableBench`,
parsing the host's bytes and packing its own (it shares only the numbers in
:mod:`drivers.nextengine.constants` with the driver, never its codec).

Fault knobs (:class:`~simulators.nextengine.faults.FaultKnobs`, settable at run time, also over the
simulator's socket). The ``*_at_view`` knobs fire once, at the frame of that
view index in the next capture, then clear themselves:

``stall_at_view``         the bulk IN endpoint halts (EPIPE) until the host clears it
``silent_at_view``        the device stops answering anything until it is re-opened (reset)
``drop_at_view``          the device falls off the bus mid-transfer (ENODEV on that handle)
``corrupt_crc_at_view``   that frame's payload gets a flipped bit (CRC-32 no longer matches)
``short_frame_at_view``   that frame is cut to half its payload
``unplugged``             (stays until cleared) the device is not on the bus at all
"""

from __future__ import annotations

import errno
import logging
import struct
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.nextengine import constants as c
from simulators.clock import Clock, SystemClock
from simulators.nextengine.faults import DeviceSideError, FaultKnobs
from simulators.nextengine.frames import pack_frame, pack_point_block
from simulators.noise import NoiseModel
from simulators.physics import SensorGeometry, TurntableBench, random_rest_pose
from simulators.workpiece import Workpiece, WorkpieceFile

logger = logging.getLogger(__name__)

#: Range unit of range image frames: 1000 nm = 1 µm per count.
RANGE_UNIT_NM = 1000

#: Sensor geometry per mode: macro sits close with fine pixels, wide further back.
MODE_SENSORS = {
    "macro": SensorGeometry(),
    "wide": SensorGeometry(distance_mm=400.0, aim_height_mm=50.0, laser_baseline_mm=100.0),
}
MODE_PROFILES = {"macro": "nextengine-macro", "wide": "nextengine-wide"}


@dataclass(frozen=True)
class DeviceTiming:
    """How long the mechanics take, on the device's clock."""

    turntable_deg_per_s: float = 360.0
    exposure_s: float = 0.05


class VirtualNextEngine:
    """A NextEngine-style scanner with a workpiece on its turntable.

    Parameters
    ----------
    workpiece : Workpiece or WorkpieceFile
        What is on the table; a file is re-read before each capture and a
        changed workpiece is put back in a new random pose (seeded).
    serial, firmware : str
    profile : str or NoiseModel, optional
        Noise for every mode; default per mode (``MODE_PROFILES``).
    seed : int
    clock : Clock, optional
    timing : DeviceTiming, optional
    vendor_id, product_id : int
        Default: the SIMULATED placeholder IDs.
    rest_pose : callable, optional
        ``rest_pose(mesh, rng) -> (4, 4)``: how a changed workpiece is put
        back on the table; default :func:`~simulators.physics.random_rest_pose`.
    """

    def __init__(self, workpiece: Workpiece | WorkpieceFile, *, serial: str = "NXS-SIM-0001",
                 firmware: str = "1.4.0-sim", profile: str | NoiseModel | None = None, seed: int = 0,
                 clock: Clock | None = None, timing: DeviceTiming | None = None,
                 vendor_id: int = c.SIM_VENDOR_ID, product_id: int = c.SIM_PRODUCT_ID,
                 rest_pose: Callable[[Any, np.random.Generator], np.ndarray] = random_rest_pose) -> None:
        self.rest_pose = rest_pose
        self.serial = serial
        self.firmware = firmware
        self.model = "NXS-1 SIMULATED"  # at most 16 ASCII bytes
        self.profile = profile
        self.seed = int(seed)
        self.clock: Clock = clock if clock is not None else SystemClock()
        self.timing = timing if timing is not None else DeviceTiming()
        self.vendor_id, self.product_id = vendor_id, product_id
        self.faults = FaultKnobs()
        self.captures = 0  # completed captures
        self._source = workpiece
        self._lock = threading.RLock()
        self._fault_lock = threading.Lock()
        self._generation = 0
        self._benches: dict[str, TurntableBench] = {}
        self._workpiece: Workpiece | None = None
        self.pose = np.eye(4)
        self._mode = "macro"
        self._position_cdeg = 0
        self._session = 0
        self._dead_session = -1
        self._silent = False
        self._halted = False
        self._frames: Iterator[bytes] | None = None
        self._state = c.STATE_IDLE
        self._views_done = 0
        self._views_total = 0

    # -- descriptors (data, as usbvirt-style backends want them) ---------------------

    def descriptors(self) -> dict[str, Any]:
        """Device, configuration, interface and endpoint descriptors as plain fields."""
        return {
            "device": dict(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0xFF,
                           bDeviceSubClass=0, bDeviceProtocol=0, bMaxPacketSize0=64,
                           idVendor=self.vendor_id, idProduct=self.product_id, bcdDevice=0x0140,
                           iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
                           address=7, bus=1, port_number=1, port_numbers=(1,), speed=3),
            "configuration": dict(bLength=9, bDescriptorType=2, wTotalLength=9 + 9 + 7,
                                  bNumInterfaces=1, bConfigurationValue=c.CONFIGURATION_VALUE,
                                  iConfiguration=0, bmAttributes=0x80, bMaxPower=250),
            "interface": dict(bLength=9, bDescriptorType=4, bInterfaceNumber=c.INTERFACE_NUMBER,
                              bAlternateSetting=0, bNumEndpoints=1, bInterfaceClass=c.INTERFACE_CLASS,
                              bInterfaceSubClass=c.INTERFACE_SUBCLASS,
                              bInterfaceProtocol=c.INTERFACE_PROTOCOL, iInterface=0),
            "endpoint": dict(bLength=7, bDescriptorType=5, bEndpointAddress=c.EP_FRAMES_IN,
                             bmAttributes=0x02, wMaxPacketSize=c.BULK_MAX_PACKET, bInterval=0,
                             bRefresh=0, bSynchAddress=0),
            "strings": {1: "Scan Station simulators", 2: self.model, 3: self.serial},
        }

    # -- sessions -----------------------------------------------------------------------

    @property
    def present(self) -> bool:
        return not self.faults.unplugged

    def attach(self) -> int:
        """Open the device: a bus reset ends silence and any capture. Returns a session id."""
        with self._lock:
            if not self.present:
                raise DeviceSideError(errno.ENODEV, "device is not on the bus")
            self._session += 1
            self._silent = False
            self._abort()
            return self._session

    def check(self, session: int, timeout_ms: int) -> None:
        """Raise what the bus would for a transfer on ``session`` now."""
        if session == self._dead_session or not self.present:
            raise DeviceSideError(errno.ENODEV, "device is gone")
        if session != self._session:
            raise DeviceSideError(errno.ENODEV, "stale handle (device was re-opened)")
        if self._silent:
            self.clock.sleep(timeout_ms / 1000.0)
            raise DeviceSideError(errno.ETIMEDOUT, f"no answer within {timeout_ms} ms")

    # -- control transfers -------------------------------------------------------------

    def control(self, session: int, request_type: int, request: int, value: int, index: int,
                data: bytes, length: int, timeout_ms: int) -> bytes:
        """One control transfer; IN replies return their bytes, OUT ones ``b""``."""
        with self._lock:
            self.check(session, timeout_ms)
            if request_type == 0x80 and request == 6:
                return self._string_descriptor(value, length)
            if request_type == c.VENDOR_IN:
                return self._vendor_in(request, length)[:length]
            if request_type == c.VENDOR_OUT:
                self._vendor_out(request, value, bytes(data))
                return b""
            raise DeviceSideError(errno.EPIPE, f"unsupported request type {request_type:#04x}")

    def _string_descriptor(self, value: int, length: int) -> bytes:
        if value >> 8 != 3:
            raise DeviceSideError(errno.EPIPE, f"unsupported descriptor {value >> 8}")
        index = value & 0xFF
        if index == 0:
            body = struct.pack("<H", 0x0409)
        else:
            text = self.descriptors()["strings"].get(index)
            if text is None:
                raise DeviceSideError(errno.EPIPE, f"no string {index}")
            body = text.encode("utf-16-le")
        return (bytes([2 + len(body), 3]) + body)[:length]

    def _vendor_in(self, request: int, length: int) -> bytes:
        if request == c.REQ_IDENTIFY:
            sensor = MODE_SENSORS[self._mode]
            caps = c.CAP_RANGE_IMAGE | c.CAP_POINT_BLOCK | c.CAP_NORMALS
            return struct.pack("<4sBBHHHHH16s", c.IDENTIFY_MAGIC, c.PROTOCOL_MAJOR, c.PROTOCOL_MINOR,
                               caps, c.MAX_VIEWS, sensor.width_px, sensor.height_px, 0,
                               self.model.encode("ascii")[:16])
        if request == c.REQ_FIRMWARE:
            return self.firmware.encode("ascii").ljust(c.STRING_LENGTH, b"\0")
        if request == c.REQ_SERIAL:
            return self.serial.encode("ascii").ljust(c.STRING_LENGTH, b"\0")
        if request == c.REQ_CALIBRATION:
            s = MODE_SENSORS[self._mode]
            return struct.pack("<ffffHHI8x", s.distance_mm, s.elevation_deg, s.aim_height_mm,
                               s.fov_deg, s.width_px, s.height_px, RANGE_UNIT_NM)
        if request == c.REQ_GET_MODE:
            return bytes([c.MODES[self._mode]])
        if request == c.REQ_GET_TURNTABLE:
            return struct.pack("<HBx", self._position_cdeg, 0)
        if request == c.REQ_STATUS:
            return struct.pack("<BBHHH", self._state, 0, self._views_done, self._views_total,
                               self._position_cdeg)
        raise DeviceSideError(errno.EPIPE, f"unknown IN request {request:#04x}")

    def _vendor_out(self, request: int, value: int, data: bytes) -> None:
        if request == c.REQ_SET_MODE:
            names = {code: name for name, code in c.MODES.items()}
            if value not in names or self._frames is not None:
                raise DeviceSideError(errno.EPIPE, f"cannot set mode {value} now")
            self._mode = names[value]
        elif request == c.REQ_SET_TURNTABLE:
            if not 0 <= value < 36000 or self._frames is not None:
                raise DeviceSideError(errno.EPIPE, f"cannot turn to {value} now")
            self._turn_to(value)
        elif request == c.REQ_START_CAPTURE:
            if len(data) != c.START_CAPTURE_LENGTH or self._frames is not None:
                raise DeviceSideError(errno.EPIPE, "bad or untimely start-capture request")
            views, content, capture_id = struct.unpack("<HBxI", data)
            if not 1 <= views <= c.MAX_VIEWS or content not in c.CONTENTS.values():
                raise DeviceSideError(errno.EPIPE, f"bad capture request ({views} views, content {content})")
            self._start(views, content, capture_id)
        elif request == c.REQ_ABORT:
            self._abort()
        else:
            raise DeviceSideError(errno.EPIPE, f"unknown OUT request {request:#04x}")

    def _turn_to(self, target_cdeg: int) -> None:
        delta = abs(target_cdeg - self._position_cdeg) % 36000
        delta_deg = min(delta, 36000 - delta) / 100.0
        self.clock.sleep(delta_deg / self.timing.turntable_deg_per_s)
        self._position_cdeg = target_cdeg

    def _abort(self) -> None:
        self._frames = None
        self._state = c.STATE_IDLE
        self._halted = False

    def clear_halt(self, session: int, endpoint: int) -> None:
        with self._lock:
            self.check(session, 1000)
            self._halted = False

    # -- bulk -----------------------------------------------------------------------------

    def bulk_read(self, session: int, endpoint: int, length: int, timeout_ms: int) -> bytes:
        """The next frame (one frame per transfer)."""
        with self._lock:
            self.check(session, timeout_ms)
            if endpoint != c.EP_FRAMES_IN:
                raise DeviceSideError(errno.EPIPE, f"no endpoint {endpoint:#04x}")
            if self._halted:
                raise DeviceSideError(errno.EPIPE, f"endpoint {endpoint:#04x} halted")
            if self._frames is None:
                # Nothing to send: the host waits out its timeout.
                self.clock.sleep(timeout_ms / 1000.0)
                raise DeviceSideError(errno.ETIMEDOUT, f"no frame within {timeout_ms} ms")
            frame = next(self._frames, None)
            if frame is None:
                self._frames = None
                self.clock.sleep(timeout_ms / 1000.0)
                raise DeviceSideError(errno.ETIMEDOUT, f"no frame within {timeout_ms} ms")
            if len(frame) > length:
                self._abort()
                raise DeviceSideError(errno.EOVERFLOW, f"frame of {len(frame)} bytes overflows {length}")
            return frame

    # -- capture --------------------------------------------------------------------------

    def _start(self, views: int, content: int, capture_id: int) -> None:
        bench = self._bench()
        bench.seed = self.seed * 1_000_003 + capture_id  # fresh noise for every capture
        self._state = c.STATE_CAPTURING
        self._views_done, self._views_total = 0, views
        self._frames = self._capture_frames(bench, views, content, capture_id)

    def refresh(self) -> bool:
        """Re-read a watched workpiece file now, unless a capture is running.

        Returns True when a changed workpiece went back on the table (in a
        new pose). Captures do the same check themselves; calling this
        between scans just does the loading early.
        """
        with self._lock:
            if self._frames is not None:
                return False
            before = self._generation
            self._bench()
            return self._generation != before

    @property
    def generation(self) -> int:
        """How many distinct workpieces have been put on the table."""
        return self._generation

    def _bench(self) -> TurntableBench:
        source = self._source
        if isinstance(source, WorkpieceFile):
            workpiece = source.current()
            changed = source.changed or self._workpiece is None
        else:
            workpiece, changed = source, self._workpiece is None
        if changed:
            self._generation += 1
            self._workpiece = workpiece
            self._benches.clear()
            # Putting the part back after carving: a new pose, seeded by generation.
            rng = np.random.default_rng([self.seed, self._generation])
            self.pose = self.rest_pose(workpiece.mesh, rng)
            logger.info("workpiece generation %d on the table (%.1f mm³)", self._generation,
                        workpiece.volume)
        bench = self._benches.get(self._mode)
        if bench is None:
            assert self._workpiece is not None
            noise = self.profile if self.profile is not None else MODE_PROFILES[self._mode]
            bench = TurntableBench(self._workpiece.mesh, noise=noise, sensor=MODE_SENSORS[self._mode],
                                   seed=self.seed)
            bench.place(self.pose)
            self._benches[self._mode] = bench
        return bench

    def _capture_frames(self, bench: TurntableBench, views: int, content: int,
                        capture_id: int) -> Iterator[bytes]:
        start = self._position_cdeg
        sequence = 0
        yield pack_frame(c.FRAME_CAPTURE_BEGIN, sequence, c.NO_VIEW, start, 0, 0,
                         struct.pack("<HBBIHxx", views, c.MODES[self._mode], content, capture_id, start))
        total_points = 0
        sensor = bench.sensor
        for k in range(views):
            target = (start + round(36000 * k / views)) % 36000
            self._turn_to(target)
            self.clock.sleep(self.timing.exposure_s)
            view = bench.capture_view(target / 100.0)
            if content == c.CONTENT_RANGE_IMAGE:
                counts = np.nan_to_num(view.range_mm * (1e6 / RANGE_UNIT_NM), nan=0.0)
                payload = np.round(counts).astype("<u4").tobytes()
                total_points += int(np.count_nonzero(counts))
            else:
                payload = pack_point_block(view.points, view.normals, view.pixels, target / 100.0)
                total_points += len(view.points)
            sequence += 1
            frame = pack_frame(c.FRAME_POINT_BLOCK if content == c.CONTENT_POINT_BLOCK else c.FRAME_RANGE_IMAGE,
                               sequence, k, target, sensor.width_px, sensor.height_px, payload)
            frame = self._apply_faults(k, frame)
            self._views_done = k + 1
            yield frame
        sequence += 1
        self._state = c.STATE_DONE
        self.captures += 1
        # The capture is over once its last frame is handed out.
        self._frames = None
        yield pack_frame(c.FRAME_CAPTURE_END, sequence, c.NO_VIEW, self._position_cdeg, 0, 0,
                         struct.pack("<HBxII", views, 0, capture_id, total_points))

    def _apply_faults(self, view: int, frame: bytes) -> bytes:
        with self._fault_lock:
            f = self.faults
            if f.stall_at_view == view:
                f.stall_at_view = None
                self._halted = True
                self._state = c.STATE_ERROR
                logger.info("fault: stalling the bulk endpoint at view %d", view)
                raise DeviceSideError(errno.EPIPE, f"endpoint {c.EP_FRAMES_IN:#04x} halted")
            if f.silent_at_view == view:
                f.silent_at_view = None
                self._silent = True
                logger.info("fault: going silent at view %d", view)
                raise DeviceSideError(errno.ETIMEDOUT, "device stopped answering")
            if f.drop_at_view == view:
                f.drop_at_view = None
                self._dead_session = self._session
                self._abort()
                logger.info("fault: dropping off the bus at view %d", view)
                raise DeviceSideError(errno.ENODEV, "device dropped off the bus")
            if f.corrupt_crc_at_view == view:
                f.corrupt_crc_at_view = None
                logger.info("fault: corrupting frame of view %d", view)
                flip = c.FRAME_HEADER_LENGTH + (len(frame) - c.FRAME_HEADER_LENGTH) // 2
                frame = frame[:flip] + bytes([frame[flip] ^ 0x10]) + frame[flip + 1:]
            if f.short_frame_at_view == view:
                f.short_frame_at_view = None
                logger.info("fault: sending a short frame for view %d", view)
                frame = frame[:c.FRAME_HEADER_LENGTH + (len(frame) - c.FRAME_HEADER_LENGTH) // 2]
        return frame

    def set_faults(self, **values: Any) -> dict[str, Any]:
        """Change fault knobs at run time; returns all knobs."""
        with self._fault_lock:
            self.faults.update(**values)
            return self.faults.as_dict()

    def state(self) -> dict[str, Any]:
        """What a test may want to know about the simulated world."""
        return {"captures": self.captures, "capturing": self._frames is not None,
                "generation": self._generation, "mode": self._mode,
                "pose": self.pose.tolist(), "turntable_deg": self._position_cdeg / 100.0,
                "serial": self.serial, "faults": self.faults.as_dict()}
