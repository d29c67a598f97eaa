"""The BQ Ciclop as the station's scanner: the Horus board's dialect in the shared pipeline.

Camera, stripe extraction, triangulation, calibration and the scan sequence
are the Digitizer-style driver's (:class:`drivers.digitizer.scanner.DigitizerScanner`);
what differs is the board (:class:`drivers.ciclop.board.CiclopBoard`) and the
camera's settings (the Ciclop's Logitech C270 at 1280x960 with a manual exposure).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from drivers.ciclop.board import CiclopBoard
from drivers.digitizer.camera import Camera, camera_from_url
from drivers.digitizer.scanner import DigitizerScanner
from drivers.digitizer.turntable import TurntableBoard
from drivers.errors import DriverConfigError

#: Settings ``from_config`` accepts: name -> (type, default). ``None`` default = required.
SETTINGS: dict[str, tuple[type, Any]] = {
    "port": (str, None),
    "camera": (str, None),
    "calibration": (str, None),
    "views": (int, 200),
    "timeout_s": (float, 2.0),
    "boot_timeout_s": (float, 4.0),
    "frame_timeout_s": (float, 5.0),
    "speed_deg_s": (float, 90.0),
    "acceleration_deg_s2": (float, 0.0),
    "camera_width": (int, 1280),
    "camera_height": (int, 960),
    "exposure": (float, 0.0),
    "stripe_threshold": (float, 25.0),
    "min_height_mm": (float, 1.0),
    "max_radius_mm": (float, 100.0),
    "max_height_mm": (float, 200.0),
}


class CiclopScanner(DigitizerScanner):
    """The station's scanner for a BQ Ciclop (Horus 0.2 firmware, two line lasers, a UVC camera).

    ``acceleration_deg_s2`` > 0 is written to the board (``$120``) when it
    differs; 0 keeps the board's. ``exposure`` > 0 sets the camera's manual
    exposure (V4L2 units of 100 us); 0 keeps its automatic exposure.
    """

    driver_name = "ciclop"
    settings_schema = SETTINGS

    @classmethod
    def read_settings(cls, settings: Mapping[str, Any]) -> dict[str, Any]:
        values = super().read_settings(settings)
        for key in ("camera_width", "camera_height"):
            if not values[key] > 0:
                raise DriverConfigError(key, f"must be positive, got {values[key]}")
        for key in ("acceleration_deg_s2", "exposure"):
            if values[key] < 0:
                raise DriverConfigError(key, f"must be >= 0 (0: keep the device's own), got {values[key]}")
        return values

    @classmethod
    def board_from_settings(cls, values: Mapping[str, Any]) -> TurntableBoard:
        acceleration = values["acceleration_deg_s2"] or None
        return CiclopBoard(values["port"], timeout_s=values["timeout_s"], boot_timeout_s=values["boot_timeout_s"],
                           speed_deg_s=values["speed_deg_s"], acceleration_deg_s2=acceleration)

    @classmethod
    def camera_from_settings(cls, values: Mapping[str, Any]) -> Camera:
        return camera_from_url(values["camera"], timeout_s=values["frame_timeout_s"], width=values["camera_width"],
                               height=values["camera_height"], exposure=values["exposure"] or None)
