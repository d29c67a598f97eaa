"""``station calibrate``: measure the Digitizer-style scanner's calibration with the chessboard plate.

Opens the board and camera the config's ``[scanner]`` table names (its
``calibration`` file need not exist yet: it is where the result goes unless
``-o`` says otherwise), turns the plate through a range of angles
(:func:`drivers.digitizer.calibrate.calibrate`), prints how well the data
fitted, and writes the calibration file atomically. A missing chessboard,
or too few usable views, is refused (exit 1) and leaves any existing file
as it was; bad options, config or output path are refused (exit 2) before
the table moves.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import sys
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from core.errors import InputError
from station.cli import add_config_option
from station.errors import ConfigError
from station.output import print_json, stdout_reserved

if TYPE_CHECKING:
    from core.capture.calibration import ChessboardPlate, ScannerCalibration
    from drivers.ciclop.board import CiclopBoard
    from drivers.digitizer.board import DigitizerBoard
    from drivers.digitizer.calibrate import CalibrationReport

logger = logging.getLogger(__name__)

#: The standard plate (:class:`core.capture.calibration.ChessboardPlate` defaults): 9 x 6 squares of 8 mm.
STANDARD_SQUARES = (9, 6)
STANDARD_SQUARE_MM = 8.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", help="measure the digitizer scanner's calibration with the chessboard plate",
        description="Stand the chessboard plate on the turntable, its printed face toward the camera and "
                    "a few cm in front of the axis. This turns it through a range of angles with the lasers "
                    "off and on, fits the laser planes and the turntable axis, prints the fit quality and "
                    "writes the calibration file the [scanner] table's calibration key names.")
    add_config_option(p)
    p.add_argument("-o", "--output", help="calibration file to write (default: the config's [scanner] calibration)")
    p.add_argument("--plate-squares", default="9x6", metavar="COLSxROWS",
                   help="printed squares across x up, e.g. 9x6 (one count odd, one even; default 9x6)")
    p.add_argument("--square-mm", type=float, default=STANDARD_SQUARE_MM, help="side of a square, mm (default 8)")
    p.add_argument("--corner-height-mm", type=float, default=None,
                   help="height of the lowest row of inner corners above the table top, mm "
                        "(default 16 for the standard 9x6, 8 mm plate; required for any other)")
    p.add_argument("--plate-margin-mm", default=None, metavar="LEFT,BOTTOM,RIGHT,TOP",
                   help="white plate around the printed squares, mm (laser points there count too; default "
                        "22,8,22,4 for the standard plate, 0 for any other: only points on the print are used)")
    p.add_argument("--intrinsics", metavar="CAMERA.json",
                   help="camera intrinsics (fx, fy, cx, cy, width, height) from a separate camera calibration, "
                        "or an earlier calibration file; without it they are fitted from the plate views, "
                        "good only to a few percent")
    p.add_argument("--angles", default=None, metavar="START:STOP:STEP|A,B,...",
                   help="table angles in degrees, STOP included (default -80:80:10)")
    p.add_argument("--lasers", default="1,2", help="laser numbers to calibrate (default 1,2)")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    p.set_defaults(func=run)
    # argparse takes "-60:60:15" or "-60,0,60" for an option name (only "-60" looks like a number to it);
    # widen its negative-number test on this parser, as no option here is spelt like a number.
    # (A private attribute: where it is missing, --angles=-60:60:15 still works.)
    if hasattr(p, "_negative_number_matcher"):
        p._negative_number_matcher = re.compile(r"^-\.?\d[\d.,:-]*$")


@dataclass(frozen=True)
class _Rig:
    """What the [scanner] table says about the devices, without reading its calibration file."""

    port: str
    camera_url: str
    calibration: Path | None
    timeout_s: float
    boot_timeout_s: float
    frame_timeout_s: float
    speed_deg_s: float
    line_numbers: bool
    stripe_threshold: float
    driver: str = "digitizer"
    acceleration_deg_s2: float = 0.0


def run(args: argparse.Namespace) -> int:
    from drivers.digitizer.board import DigitizerBoard
    from drivers.digitizer.calibrate import DEFAULT_ANGLES_DEG, calibrate
    from drivers.digitizer.calibration import load_calibration, load_intrinsics, save_calibration
    from drivers.digitizer.camera import camera_from_url
    from drivers.errors import CaptureError
    from station.config import load_config

    # Everything that can be refused is checked before the table moves.
    plate = _plate(args)
    angles_deg = _angles(args.angles) if args.angles is not None else DEFAULT_ANGLES_DEG
    lasers = _lasers(args.lasers)
    config = load_config(args.config)
    rig = _rig(config.scanner, config.path)
    output = Path(args.output) if args.output else rig.calibration
    if output is None:
        raise InputError("no output file: pass -o, or set calibration = \"...\" in the [scanner] table")
    _check_writable(output)
    intrinsics = load_intrinsics(args.intrinsics) if args.intrinsics else None
    previous = _previous(output, load_calibration)

    if rig.driver == "ciclop":
        from drivers.ciclop.board import CiclopBoard

        board: CiclopBoard | DigitizerBoard = CiclopBoard(rig.port, timeout_s=rig.timeout_s, boot_timeout_s=rig.boot_timeout_s,
                                 speed_deg_s=rig.speed_deg_s, acceleration_deg_s2=rig.acceleration_deg_s2 or None)
    else:
        board = DigitizerBoard(rig.port, timeout_s=rig.timeout_s, boot_timeout_s=rig.boot_timeout_s,
                               line_numbers=rig.line_numbers, speed_deg_s=rig.speed_deg_s)
    camera = camera_from_url(rig.camera_url, timeout_s=rig.frame_timeout_s)
    progress = _progress if sys.stderr.isatty() else None
    with stdout_reserved() as out:
        with board:
            camera.open()
            try:
                frame = camera.grab(rig.frame_timeout_s)
                if intrinsics is not None and (intrinsics.width, intrinsics.height) != frame.shape[::-1]:
                    raise InputError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} pixels, the "
                                     f"camera delivers {frame.shape[1]}x{frame.shape[0]}", args.intrinsics)
                try:
                    report = calibrate(board, camera, plate, intrinsics=intrinsics, lasers=lasers,
                                       angles_deg=angles_deg, stripe_threshold=rig.stripe_threshold,
                                       frame_timeout_s=rig.frame_timeout_s, progress=progress)
                except CaptureError as exc:
                    raise CaptureError(f"calibration refused: {exc} (looking for the {_plate_text(plate)} "
                                       f"plate; {output} left as it was)") from exc
                finally:
                    if progress is not None:
                        print(file=sys.stderr)
            finally:
                camera.close()
        try:
            save_calibration(output, report.calibration)
        except OSError as exc:
            raise InputError(f"cannot write calibration ({exc.strerror or exc})", output) from exc
        summary = _summary(report, output, intrinsics is None, len(angles_deg), previous)
        if args.json:
            print_json(out, summary)
        else:
            _print_summary(out, summary)
    return 0


def _plate(args: argparse.Namespace) -> ChessboardPlate:
    from core.capture.calibration import ChessboardPlate

    text = args.plate_squares.lower().replace(" ", "")
    cols_text, sep, rows_text = text.partition("x")
    if not sep or not cols_text.isdigit() or not rows_text.isdigit():
        raise InputError(f"--plate-squares must look like 9x6, got {args.plate_squares!r}")
    cols, rows = int(cols_text), int(rows_text)
    if cols < 3 or rows < 3:
        raise InputError(f"--plate-squares: need at least 3x3 squares, got {cols}x{rows}")
    if (cols - rows) % 2 == 0:
        # Inner corners (one fewer each way) must be one odd, one even, or the finder's order is ambiguous.
        raise InputError(f"--plate-squares: one count must be odd and one even (the board's orientation "
                         f"is ambiguous otherwise), got {cols}x{rows}")
    square_mm = float(args.square_mm)
    if not (math.isfinite(square_mm) and square_mm > 0):
        raise InputError(f"--square-mm must be positive, got {args.square_mm}")
    standard = (cols, rows) == STANDARD_SQUARES and square_mm == STANDARD_SQUARE_MM
    base = ChessboardPlate()
    if args.corner_height_mm is not None:
        height_mm = float(args.corner_height_mm)
        if not (math.isfinite(height_mm) and height_mm > 0):
            raise InputError(f"--corner-height-mm must be positive, got {args.corner_height_mm}")
    elif standard:
        height_mm = base.lowest_corner_height_mm
    else:
        raise InputError("--corner-height-mm is required for a plate other than the standard 9x6, 8 mm one "
                         "(it places the table top on the axis)")
    s = square_mm
    print_min, print_max = (-s, -s), ((cols - 1) * s, (rows - 1) * s)   # squares reach one beyond the corners
    if args.plate_margin_mm is not None:
        margins = _numbers(args.plate_margin_mm, "--plate-margin-mm")
        if len(margins) != 4 or any(m < 0 for m in margins):
            raise InputError(f"--plate-margin-mm needs four margins >= 0 (left,bottom,right,top), "
                             f"got {args.plate_margin_mm!r}")
        left, bottom, right, top = margins
        plate_min, plate_max = (print_min[0] - left, print_min[1] - bottom), (print_max[0] + right, print_max[1] + top)
    elif standard:
        plate_min, plate_max = base.plate_min_mm, base.plate_max_mm
    else:
        plate_min, plate_max = print_min, print_max
    return replace(base, square_mm=s, inner_cols=cols - 1, inner_rows=rows - 1, lowest_corner_height_mm=height_mm,
                   plate_min_mm=plate_min, plate_max_mm=plate_max)


def _plate_text(plate: ChessboardPlate) -> str:
    return f"{plate.inner_cols + 1}x{plate.inner_rows + 1}-square, {plate.square_mm:g} mm"


def _numbers(text: str, option: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        raise InputError(f"{option}: not a comma-separated list of numbers: {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{option}: numbers must be finite, got {text!r}")
    return values


def _angles(text: str) -> tuple[float, ...]:
    """``START:STOP:STEP`` (STOP included when reached) or ``A,B,C``, degrees."""
    if ":" in text:
        parts = _numbers(text.replace(":", ","), "--angles")
        if len(parts) != 3 or parts[2] == 0 or (parts[1] - parts[0]) * parts[2] < 0:
            raise InputError(f"--angles START:STOP:STEP needs a step toward STOP, got {text!r}")
        start, stop, step = parts
        count = math.floor((stop - start) / step + 1e-9) + 1
        angles = tuple(start + i * step for i in range(count))
    else:
        angles = tuple(_numbers(text, "--angles"))
    if len(set(angles)) < 3:
        raise InputError(f"--angles: need at least 3 different angles, got {text!r}")
    if any(abs(a) > 180 for a in angles):
        raise InputError(f"--angles: angles must be within -180..180 deg, got {text!r}")
    return angles


def _lasers(text: str) -> tuple[int, ...]:
    from drivers.digitizer.constants import LASERS

    try:
        lasers = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise InputError(f"--lasers: not a comma-separated list of laser numbers: {text!r}") from None
    bad = [n for n in lasers if n not in LASERS]
    if bad or len(set(lasers)) != len(lasers):
        raise InputError(f"--lasers: each of {', '.join(map(str, LASERS))} at most once, got {text!r}")
    return lasers


def _rig(settings: Mapping[str, Any], path: Path | None) -> _Rig:
    """Check the [scanner] table as the digitizer driver would, except that its calibration may not exist yet."""
    from drivers.ciclop.scanner import CiclopScanner
    from drivers.digitizer.scanner import DigitizerScanner
    from drivers.errors import DriverConfigError

    where = f"{path}: [scanner]" if path is not None else "[scanner]"
    values = dict(settings)
    driver = values.pop("driver", None)
    if driver not in ("digitizer", "ciclop"):
        raise ConfigError(f"{where} driver is {driver!r}: station calibrate is for driver = \"digitizer\"")
    scanner = CiclopScanner if driver == "ciclop" else DigitizerScanner
    try:
        values = scanner.read_settings(values, optional=("calibration",))
    except DriverConfigError as exc:
        raise ConfigError(f"{where} {exc}") from None
    calibration = values.get("calibration")
    return _Rig(port=values["port"], camera_url=values["camera"],
                calibration=Path(calibration) if calibration else None, timeout_s=values["timeout_s"],
                boot_timeout_s=values["boot_timeout_s"], frame_timeout_s=values["frame_timeout_s"],
                speed_deg_s=values["speed_deg_s"], line_numbers=values.get("line_numbers", True),
                stripe_threshold=values["stripe_threshold"], driver=driver,
                acceleration_deg_s2=values.get("acceleration_deg_s2", 0.0))


def _check_writable(output: Path) -> None:
    """Refuse an output the atomic write would fail on, before a minutes-long capture.

    Tries a temporary file where :func:`core.io.atomic.atomic_path` will make
    one (beside the output), and removes it; creates no directories.
    """
    if output.is_dir():
        raise InputError("is a directory, not a calibration file path", output)
    parent = output.parent
    ancestor = parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"cannot write calibration ({ancestor} is not a directory)", output)
    if ancestor != parent:
        if not os.access(ancestor, os.W_OK | os.X_OK):
            raise InputError(f"cannot write calibration (cannot create {parent})", output)
        return
    try:
        fd, name = tempfile.mkstemp(prefix=f".{output.stem}.", suffix=".check", dir=parent)
    except OSError as exc:
        raise InputError(f"cannot write calibration ({exc.strerror or exc})", output) from exc
    os.close(fd)
    os.unlink(name)


def _previous(output: Path, load: Callable[[Path], ScannerCalibration]) -> ScannerCalibration | None:
    """The calibration now in ``output``, if there is a readable one (to show what changed)."""
    if not output.is_file():
        return None
    try:
        return load(output)
    except InputError as exc:
        logger.warning("existing %s is not a readable calibration (%s); it will be replaced", output, exc)
        return None


def _summary(report: CalibrationReport, output: Path, fitted_intrinsics: bool, angles: int,
             previous: ScannerCalibration | None) -> dict[str, Any]:
    cal = report.calibration
    axis = cal.axis
    # Distance from the camera centre (the camera frame's origin) to the axis line.
    camera_distance_mm = axis.distance_to_mm(np.zeros(3))
    lasers = {}
    for n, plane in sorted(cal.lasers.items()):
        lasers[str(n)] = {"rms_mm": report.laser_rms_mm[n], "points": report.laser_points[n],
                          "normal": plane.normal, "distance_mm": plane.distance_mm,
                          # How far the plane misses the axis at the table: where the workpiece stands.
                          "axis_offset_mm": abs(float(plane.normal @ axis.origin_mm - plane.distance_mm))}
    summary: dict[str, Any] = {
        "output": str(output), "digest": cal.digest(), "views": report.views, "angles": angles,
        "reprojection_px": report.reprojection_px, "intrinsics": "fitted" if fitted_intrinsics else "given",
        "camera": {k: getattr(cal.camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")},
        "lasers": lasers,
        "axis": {"origin_mm": axis.origin_mm, "direction": axis.direction, "camera_distance_mm": camera_distance_mm},
        "previous": None,
    }
    if previous is not None:
        moved_deg = math.degrees(math.acos(min(1.0, float(axis.direction @ previous.axis.direction))))
        summary["previous"] = {
            "digest": previous.digest(), "axis_moved_mm": float(np.linalg.norm(axis.origin_mm - previous.axis.origin_mm)),
            "axis_turned_deg": moved_deg,
            "laser_turned_deg": {str(n): cal.lasers[n].angle_to_deg(previous.lasers[n])
                                 for n in sorted(cal.lasers) if n in previous.lasers}}
    return summary


def _print_summary(out: TextIO, s: dict[str, Any]) -> None:
    axis = s["axis"]
    lines = [f"calibrated from {s['views']} chessboard views at {s['angles']} table angles"
             + (" (camera intrinsics fitted from these views: a few percent only)" if s["intrinsics"] == "fitted"
                else ""),
             f"  reprojection error  {s['reprojection_px']:.3f} px RMS"]
    for n, laser in s["lasers"].items():
        lines.append(f"  laser {n} plane       {laser['rms_mm']:.3f} mm residual over {laser['points']} points, "
                     f"passes {laser['axis_offset_mm']:.2f} mm from the axis")
    origin, direction = (", ".join(f"{v:.2f}" for v in axis[k]) for k in ("origin_mm", "direction"))
    lines.append(f"  turntable axis      {axis['camera_distance_mm']:.1f} mm from the camera, table centre at "
                 f"({origin}) mm, up ({direction}) in the camera frame")
    prev = s["previous"]
    if prev is not None:
        turned = ", ".join(f"laser {n} {v:.2f} deg" for n, v in prev["laser_turned_deg"].items())
        lines.append(f"  since {prev['digest']}: axis moved {prev['axis_moved_mm']:.2f} mm, "
                     f"turned {prev['axis_turned_deg']:.2f} deg; {turned}")
    lines.append(f"wrote calibration {s['digest']} to {s['output']}")
    print("\n".join(lines), file=out)


def _progress(done: int, total: int) -> None:
    bar = "#" * round(20 * done / total)
    print(f"\rcalibrating [{bar:<20}] {done}/{total}", end="", file=sys.stderr, flush=True)
