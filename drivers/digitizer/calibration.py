"""Calibration files for the Digitizer-style scanner.

A calibration is data (:class:`core.calibration.ScannerCalibration`: camera
intrinsics, laser planes, turntable axis) kept in a JSON file the station
loads at start-up::

    {"format": "scan-station/digitizer-calibration", "version": 1,
     "camera": {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ...},
     "lasers": {"1": {"normal": [nx, ny, nz], "distance_mm": d}, "2": {...}},
     "axis": {"origin_mm": [x, y, z], "direction": [dx, dy, dz]}}

All in the camera frame, millimetres. The routine that measures one is in
:mod:`drivers.digitizer.calibrate`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from core.atomic import atomic_write_bytes
from core.calibration import ScannerCalibration
from core.errors import InputError

logger = logging.getLogger(__name__)

FORMAT = "scan-station/digitizer-calibration"
VERSION = 1


def load_calibration(path: str | Path) -> ScannerCalibration:
    """Read a calibration file.

    Raises
    ------
    InputError
        Missing, not JSON, another format, or a missing or bad value (named).
    """
    path = Path(path)
    try:
        data: Any = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InputError("calibration file not found", path) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read calibration file ({exc})", path) from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"not JSON (line {exc.lineno}: {exc.msg})", path) from exc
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
