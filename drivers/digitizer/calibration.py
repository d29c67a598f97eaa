"""Calibration files for the Digitizer-style scanner.

A calibration is data (:class:`core.capture.calibration.ScannerCalibration`: camera
intrinsics, laser planes, turntable axis) kept in a JSON file the station
loads at start-up::

    {"format": "scan-station/digitizer-calibration", "version": 1,
     "camera": {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ...},
     "lasers": {"1": {"normal": [nx, ny, nz], "distance_mm": d}, "2": {...}},
     "axis": {"origin_mm": [x, y, z], "direction": [dx, dy, dz]}}

All in the camera frame, millimetres. The routine that measures one is in
:mod:`drivers.digitizer.calibrate`; the camera intrinsics it starts from are
read by :func:`load_intrinsics` from a file of either layout::

    {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ...}

or a calibration file as above (its ``camera`` is used: re-calibrating the
lasers and axis while keeping a camera calibrated beforehand).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from core.capture.calibration import CameraIntrinsics, ScannerCalibration
from core.errors import InputError
from core.io.atomic import atomic_write_bytes

logger = logging.getLogger(__name__)

FORMAT = "scan-station/digitizer-calibration"
VERSION = 1


def _read_json(path: Path, what: str) -> Any:
    """The JSON content of ``path``; a missing, unreadable or malformed file is an InputError."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InputError(f"{what} not found", path) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {what} ({exc})", path) from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"not JSON (line {exc.lineno}: {exc.msg})", path) from exc


def load_calibration(path: str | Path) -> ScannerCalibration:
    """Read a calibration file.

    Raises
    ------
    InputError
        Missing, not JSON, another format, or a missing or bad value (named).
    """
    path = Path(path)
    data = _read_json(path, "calibration file")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"not a Digitizer calibration file (expected format {FORMAT!r})", path)
    if data.get("version") != VERSION:
        raise InputError(f"calibration version {data.get('version')!r} not supported (expected {VERSION})", path)
    try:
        return ScannerCalibration.from_dict(data)
    except KeyError as exc:
        raise InputError(f"calibration lacks {exc.args[0]!r}", path) from exc
    except (ValueError, TypeError) as exc:
        raise InputError(f"bad calibration value ({exc})", path) from exc


def save_calibration(path: str | Path, calibration: ScannerCalibration) -> None:
    """Write a calibration file atomically."""
    data = {"format": FORMAT, "version": VERSION, **calibration.to_dict()}
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())
    logger.info("calibration %s written to %s", calibration.digest(), path)


def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Read pinhole camera intrinsics (pixels) from a camera file or a calibration file.

    Raises
    ------
    InputError
        Missing, not JSON, neither layout, or a missing or bad value (named).
    """
    path = Path(path)
    data = _read_json(path, "camera intrinsics file")
    camera = data.get("camera", data) if isinstance(data, dict) else None
    if not isinstance(camera, dict):
        raise InputError("not a camera intrinsics file (expected fx, fy, cx, cy, width, height)", path)
    keys = ("fx", "fy", "cx", "cy", "width", "height")
    missing = [k for k in keys if k not in camera]
    if missing:
        raise InputError(f"camera intrinsics lack {', '.join(repr(k) for k in missing)}", path)
    try:
        values = {k: float(camera[k]) for k in keys}
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad camera intrinsics value ({exc})", path) from exc
    if not all(math.isfinite(v) for v in values.values()):
        raise InputError("camera intrinsics must be finite numbers", path)
    if not (values["fx"] > 0 and values["fy"] > 0):
        raise InputError("camera focal lengths fx, fy must be positive", path)
    if not all(values[k] >= 1 and values[k] == int(values[k]) for k in ("width", "height")):
        raise InputError("camera width and height must be positive whole pixels", path)
    return CameraIntrinsics(fx=values["fx"], fy=values["fy"], cx=values["cx"], cy=values["cy"],
                            width=int(values["width"]), height=int(values["height"]))
