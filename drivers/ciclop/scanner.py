"""The BQ Ciclop as the station's scanner: the Horus board's dialect in the shared pipeline.

Camera, stripe extraction, triangulation, calibration and the scan sequence
are the Digitizer-style driver's (:class:`drivers.digitizer.scanner.DigitizerScanner`);
what differs is the board (:class:`drivers.ciclop.board.CiclopBoard`) and the
camera's settings (the Ciclop's Logitech C270 at 1280x960 with a manual exposure).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from drivers.ciclop.board import CiclopBoard
from drivers.config import Setting
from drivers.digitizer.camera import Camera, camera_from_url
from drivers.digitizer.scanner import SETTINGS as DIGITIZER_SETTINGS
from drivers.digitizer.scanner import DigitizerScanner
from drivers.digitizer.turntable import TurntableBoard

_DIGITIZER = {s.name: s for s in DIGITIZER_SETTINGS}
_KEEP = "0: keep the device's own"
#: The ``[scanner]`` keys ``from_config`` reads: the Digitizer's (without ``line_numbers``,
#: Horus has none), some defaults the Ciclop's, and its camera's.
SETTINGS: tuple[Setting, ...] = (
    *(_DIGITIZER[k] for k in ("port", "camera", "calibration")),
    replace(_DIGITIZER["views"], default=200),
    _DIGITIZER["timeout_s"],
    replace(_DIGITIZER["boot_timeout_s"], default=4.0),
    *(_DIGITIZER[k] for k in ("frame_timeout_s", "speed_deg_s")),
    Setting("acceleration_deg_s2", float, 0.0, f"table acceleration written to the board ($120); {_KEEP}",
            minval=0, note=_KEEP),
    Setting("camera_width", int, 1280, "camera frame width (pixels)", above=0),
    Setting("camera_height", int, 960, "camera frame height (pixels)", above=0),
    Setting("exposure", float, 0.0, f"manual exposure (V4L2 units of 100 us); {_KEEP}", minval=0, note=_KEEP),
    *(_DIGITIZER[k] for k in ("stripe_threshold", "min_height_mm", "max_radius_mm", "max_height_mm")),
)


class CiclopScanner(DigitizerScanner):
    """The station's scanner for a BQ Ciclop (Horus 0.2 firmware, two line lasers, a UVC camera).

    ``acceleration_deg_s2`` > 0 is written to the board (``$120``) when it
    differs; 0 keeps the board's. ``exposure`` > 0 sets the camera's manual
    exposure (V4L2 units of 100 us); 0 keeps its automatic exposure.
    """

    driver_name = "ciclop"
    settings_schema = SETTINGS

    @classmethod
    def board_from_settings(cls, values: Mapping[str, Any]) -> TurntableBoard:
        acceleration = values["acceleration_deg_s2"] or None
        return CiclopBoard(values["port"], timeout_s=values["timeout_s"], boot_timeout_s=values["boot_timeout_s"],
                           speed_deg_s=values["speed_deg_s"], acceleration_deg_s2=acceleration)

    @classmethod
    def camera_from_settings(cls, values: Mapping[str, Any]) -> Camera:
        return camera_from_url(values["camera"], timeout_s=values["frame_timeout_s"], width=values["camera_width"],
                               height=values["camera_height"], exposure=values["exposure"] or None)
