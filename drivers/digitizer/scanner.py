"""The Digitizer-style scanner: board + camera + calibration -> a merged cloud.

For each of ``views`` table angles: a frame with the lasers off, then one
per laser with only that laser on; laser-on minus laser-off gives the
stripe, :mod:`core.capture.triangulation` turns it into turntable-frame points. Both
lasers' points are merged, with per-point ``laser``, ``view`` and ``angle_deg``
fields. Points outside the scan volume (the table top itself, beyond the
platter) are dropped.

Lasers and motor are switched off on every way out of :meth:`capture` and
:meth:`close` (errors and Ctrl-C included).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Collection, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Self

import numpy as np

from core.capture.calibration import ScannerCalibration
from core.capture.triangulation import camera_to_turntable, triangulate_view
from core.types import SENSOR_FIELDS, PointCloud
from drivers.base import DeviceIdentity, ProgressCallback, Scan
from drivers.config import Section, Setting
from drivers.digitizer.board import DigitizerBoard
from drivers.digitizer.calibration import load_calibration
from drivers.digitizer.camera import Camera, camera_from_url
from drivers.digitizer.turntable import TurntableBoard
from drivers.errors import CaptureError, DeviceError, DeviceTimeoutError

logger = logging.getLogger(__name__)

#: The ``[scanner]`` keys ``from_config`` reads (:mod:`drivers.config`).
SETTINGS: tuple[Setting, ...] = (
    Setting("port", str, doc="the board's serial device or pyserial URL"),
    Setting("camera", str, doc="the camera: /dev/videoN or a simulator URL"),
    Setting("calibration", str, doc="calibration file (station calibrate writes it)"),
    Setting("views", int, 90, "table angles per full turn", minval=1, maxval=6400),
    Setting("timeout_s", float, 2.0, "the board's reply timeout", above=0),
    Setting("boot_timeout_s", float, 3.0, "wait for the board's banner after opening the port", above=0),
    Setting("frame_timeout_s", float, 5.0, "wait for one camera frame", above=0),
    Setting("speed_deg_s", float, 90.0, "table speed", above=0),
    Setting("line_numbers", bool, True, "number and checksum the board's commands"),
    Setting("stripe_threshold", float, 25.0, "laser-on minus laser-off intensity of a stripe (8-bit)", above=0),
    Setting("min_height_mm", float, 1.0, "scan volume: lowest point kept above the table"),
    Setting("max_radius_mm", float, 100.0, "scan volume: farthest point kept from the axis", above=0),
    Setting("max_height_mm", float, 200.0, "scan volume: highest point kept above the table", above=0),
)


#: One laser's stripe points at one view: points (k, 3), laser, view, angle_deg,
#: intensity (k,), and the camera centre (3,) in the turntable frame.
_ViewPart = tuple[np.ndarray, int, int, float, np.ndarray, np.ndarray]


class DigitizerScanner:
    """The station's scanner for a laser turntable; the board's dialect is pluggable.

    Parameters
    ----------
    board : TurntableBoard
        :class:`DigitizerBoard` here; :class:`drivers.ciclop.scanner.CiclopScanner` plugs in the Ciclop's.
    camera : Camera
    calibration : ScannerCalibration
    views : int
        Table angles per full turn.
    stripe_threshold : float
        Minimum laser-on minus laser-off intensity (8-bit levels) of a stripe.
    min_height_mm, max_height_mm, max_radius_mm : float
        The scan volume above the table, in the turntable frame.
    frame_timeout_s : float
    """

    #: The ``[scanner] driver`` name, and the table of settings ``from_config`` reads.
    driver_name = "digitizer"
    settings_schema: tuple[Setting, ...] = SETTINGS

    def __init__(self, board: TurntableBoard, camera: Camera, calibration: ScannerCalibration, *,
                 views: int = 90, stripe_threshold: float = 25.0, min_height_mm: float = 1.0,
                 max_height_mm: float = 200.0, max_radius_mm: float = 100.0,
                 frame_timeout_s: float = 5.0, lasers: Sequence[int] | None = None) -> None:
        self.board = board
        self.camera = camera
        self.calibration = calibration
        self.views = views
        self.stripe_threshold = stripe_threshold
        self.min_height_mm, self.max_height_mm = min_height_mm, max_height_mm
        self.max_radius_mm = max_radius_mm
        self.frame_timeout_s = frame_timeout_s
        self.lasers = tuple(sorted(calibration.lasers)) if lasers is None else tuple(lasers)

    @classmethod
    def from_config(cls, settings: Mapping[str, Any]) -> Self:
        """Build from the station's ``[scanner]`` table (without ``driver``).

        Raises
        ------
        DriverConfigError
            An unknown key, a missing required key, or a value of the wrong type or range.
        InputError
            The calibration file is missing or bad (names the file).
        """
        values = cls.read_settings(settings)
        calibration = load_calibration(Path(values["calibration"]))
        board = cls.board_from_settings(values)
        camera = cls.camera_from_settings(values)
        return cls(board, camera, calibration, views=values["views"],
                   stripe_threshold=values["stripe_threshold"], min_height_mm=values["min_height_mm"],
                   max_height_mm=values["max_height_mm"], max_radius_mm=values["max_radius_mm"],
                   frame_timeout_s=values["frame_timeout_s"])

    @classmethod
    def read_settings(cls, settings: Mapping[str, Any], optional: Collection[str] = ()) -> dict[str, Any]:
        """Type- and range-check a ``[scanner]`` table against :attr:`settings_schema`, defaults filled in.

        ``optional`` names required keys that may be left out (``None`` then):
        ``station calibrate`` checks a table whose calibration it is about to write.

        Raises
        ------
        DriverConfigError
            An unknown key, a missing required key, or a value of the wrong type or range.
        """
        schema = tuple(replace(s, default=None) if s.name in optional else s for s in cls.settings_schema)
        return Section(settings, owner=f"{cls.driver_name} driver").read(schema)

    @classmethod
    def board_from_settings(cls, values: Mapping[str, Any]) -> TurntableBoard:
        """This dialect's board, from checked settings (not opened)."""
        return DigitizerBoard(values["port"], timeout_s=values["timeout_s"],
                              boot_timeout_s=values["boot_timeout_s"], line_numbers=values["line_numbers"],
                              speed_deg_s=values["speed_deg_s"])

    @classmethod
    def camera_from_settings(cls, values: Mapping[str, Any]) -> Camera:
        return camera_from_url(values["camera"], timeout_s=values["frame_timeout_s"])

    # -- life cycle ----------------------------------------------------------------------

    def open(self) -> None:
        self.board.open()
        try:
            self.camera.open()
        except BaseException:
            self.board.close()
            raise

    def close(self) -> None:
        try:
            self.board.close()
        finally:
            self.camera.close()

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def identify(self) -> DeviceIdentity:
        banner = self.board.banner
        return DeviceIdentity(driver=self.driver_name, model=banner.name if banner else self.driver_name,
                              serial=self.board.port, firmware=banner.version_text if banner else "",
                              profile=f"{self.views} views, {len(self.lasers)} lasers",
                              calibration_hash=self.calibration.digest())

    # -- capture -------------------------------------------------------------------------

    def capture(self, views: int | None = None, progress: ProgressCallback | None = None) -> Scan:
        """Turn the table once, triangulating both lasers at each view.

        Raises
        ------
        CaptureError
            The camera stopped delivering frames, or nothing was seen.
        DeviceDisconnectedError
            The board went away.
        """
        views = self.views if views is None else int(views)
        if views < 1:
            raise ValueError(f"views must be >= 1, got {views}")
        started_s = time.time()
        start_deg = self.board.angle_deg
        parts: list[_ViewPart] = []
        try:
            for laser in self.lasers:
                self.board.set_laser(laser, False)
            for view in range(views):
                angle = self.board.move_to(start_deg + view * 360.0 / views)
                off = self._grab(view).astype(np.float32)
                for laser in self.lasers:
                    self.board.set_laser(laser, True)
                    on = self._grab(view).astype(np.float32)
                    self.board.set_laser(laser, False)
                    pts, _, peak = triangulate_view(on - off, self.calibration, laser, angle,
                                                    threshold=self.stripe_threshold)
                    keep = self._in_volume(pts)
                    parts.append((pts[keep], laser, view, angle, peak[keep],
                                  camera_to_turntable(np.zeros((1, 3)), self.calibration, angle)[0]))
                if progress is not None:
                    progress(view + 1, views)
        finally:
            # Lasers and motor off however we leave (errors, Ctrl-C): steppers overheat, lasers dazzle.
            self.board.safe_off()
        cloud = self._merge(parts)
        if len(cloud) == 0:
            raise CaptureError(f"{self.board.port}: no laser stripe seen in {views} views (empty table?)")
        finished_s = time.time()
        logger.info("%s scan: %d points from %d views in %.1f s", self.driver_name, len(cloud), views,
                    finished_s - started_s)
        return Scan(cloud=cloud, identity=self.identify(), mode="turntable", views=views, started_s=started_s,
                    finished_s=finished_s, units="mm",
                    meta={"start_angle_deg": start_deg, "steps_per_rev": self.board.steps_per_rev,
                          "lasers": list(self.lasers), "board_resends": self.board.resends})

    def _grab(self, view: int) -> np.ndarray:
        try:
            return self.camera.grab(self.frame_timeout_s)
        except DeviceTimeoutError as exc:
            raise CaptureError(f"{self.camera.url}: camera stopped delivering frames at view {view} ({exc})") from exc
        except DeviceError as exc:
            if isinstance(exc, CaptureError):
                raise
            raise CaptureError(f"{self.camera.url}: frame at view {view} failed ({exc})") from exc

    def _in_volume(self, points: np.ndarray) -> np.ndarray:
        radius = np.hypot(points[:, 0], points[:, 1])
        return ((points[:, 2] > self.min_height_mm) & (points[:, 2] < self.max_height_mm)
                & (radius < self.max_radius_mm))

    @staticmethod
    def _merge(parts: list[_ViewPart]) -> PointCloud:
        if not parts:
            return PointCloud(points=np.zeros((0, 3)), fields={})
        points = np.vstack([p[0] for p in parts])
        sizes = [len(p[0]) for p in parts]
        fields: dict[str, np.ndarray] = {
            "laser": np.repeat(np.array([p[1] for p in parts], dtype=np.int32), sizes),
            "view": np.repeat(np.array([p[2] for p in parts], dtype=np.int32), sizes),
            "angle_deg": np.repeat(np.array([p[3] for p in parts], dtype=np.float64), sizes),
            "intensity": np.concatenate([p[4] for p in parts]).astype(np.float32),
        }
        # The camera centre of each view: lines of sight are free-space evidence (core.points.freespace).
        sensor = np.repeat(np.array([p[5] for p in parts], dtype=np.float64), sizes, axis=0)
        fields.update({name: sensor[:, i] for i, name in enumerate(SENSOR_FIELDS)})
        return PointCloud(points=points, normals=None, fields=fields)
