"""The skeleton both laser-turntable ``station simulate`` commands share (``digitizer``, ``ciclop``).

Each serves a board on a pty and a camera on a Unix socket over a workpiece file (or the
chessboard plate), writes the true calibration and a complete station config, prints where
it serves, and runs until Ctrl-C or SIGTERM. What differs (the board's fault knobs, the
config's ``[scanner]`` section, the simulator class) the command passes in.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from core.capture.calibration import ChessboardPlate
from core.errors import InputError
from core.io.atomic import atomic_write_bytes
from drivers.digitizer.calibration import save_calibration
from simulators.digitizer.scene import BenchOptics, plate_object


def toml_string(value: str | Path) -> str:
    # JSON string escapes are valid TOML basic-string escapes.
    return json.dumps(str(value))


def add_common_arguments(p: argparse.ArgumentParser, *, name: str, views: int, reset_delay_s: float,
                         reset_delay_help: str, supersample_help: str) -> argparse._ArgumentGroup:
    """The workpiece, config, camera and boot options; returns the "fault knobs" group, banner knob added."""
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--workpiece", help="workpiece mesh in mm (STL...); re-read when it changes")
    what.add_argument("--plate", action="store_true",
                      help="stand the standard chessboard plate on the table (for station calibrate)")
    p.add_argument("--write-config", required=True, metavar="STATION.toml",
                   help="write a station config that uses this simulator")
    p.add_argument("--seed", type=int, default=0, help="poses, optics imperfections, sensor noise")
    p.add_argument("--data-dir", help="station data directory (default: station-data beside the config)")
    p.add_argument("--socket", help=f"camera socket (default: <data-dir>/{name}-camera.sock)")
    p.add_argument("--views", type=int, default=views, help="views per scan written to the config")
    p.add_argument("--width", type=int, default=320, help="camera width, pixels")
    p.add_argument("--height", type=int, default=240, help="camera height, pixels")
    p.add_argument("--view-width-mm", type=float, default=120.0,
                   help="width the camera sees at the turntable axis, mm")
    p.add_argument("--supersample", type=int, default=None, help=supersample_help)
    p.add_argument("--reset-delay-s", type=float, default=reset_delay_s, help=reset_delay_help)
    faults = p.add_argument_group("fault knobs")
    faults.add_argument("--no-banner", action="store_true", help="never print the firmware banner")
    return faults


@dataclass
class Setup:
    """What the common options resolve to, checked."""

    name: str
    workpiece: Path | None
    supersample: int
    config_path: Path
    data_dir: Path
    socket_path: Path
    optics: BenchOptics
    extra_objects: list[Any]


def prepare(args: argparse.Namespace, name: str) -> Setup:
    """Check the common options (:class:`InputError` names the bad one) and create the data directory."""
    workpiece = None if args.plate else Path(args.workpiece)
    if workpiece is not None and not workpiece.is_file():
        raise InputError("no such workpiece file", workpiece)
    supersample = args.supersample if args.supersample is not None else (2 if args.plate else 1)
    for option, value in (("views", args.views), ("width", args.width), ("height", args.height),
                          ("supersample", supersample)):
        if value < 1:
            raise InputError(f"--{option} must be positive, got {value}")
    if not args.view_width_mm > 0:
        raise InputError(f"--view-width-mm must be positive, got {args.view_width_mm}")
    if args.reset_delay_s < 0:
        raise InputError(f"--reset-delay-s must be >= 0, got {args.reset_delay_s}")
    config_path = Path(args.write_config).resolve()
    data_dir = Path(args.data_dir).resolve() if args.data_dir else config_path.parent / "station-data"
    socket_path = Path(args.socket).resolve() if args.socket else data_dir / f"{name}-camera.sock"
    data_dir.mkdir(parents=True, exist_ok=True)
    optics = BenchOptics.default(width=args.width, height=args.height, seed=args.seed,
                                 view_width_mm=args.view_width_mm)
    extra = [plate_object(ChessboardPlate())[0]] if args.plate else []
    return Setup(name, workpiece, supersample, config_path, data_dir, socket_path, optics, extra)


def serve(args: argparse.Namespace, setup: Setup, make_simulator: Callable[[], Any],
          station_config: Callable[[Path, str, str, Path, int], str], *, plate_note: bool = False) -> int:
    """Start the simulator, write calibration and config, print where it serves, run until stopped.

    ``station_config(data_dir, port, camera_url, calibration, views)`` is the config's text;
    ``plate_note`` prints where the camera intrinsics went when the plate is on the table.
    """
    name, data_dir = setup.name, setup.data_dir
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = signal.signal(signal.SIGTERM, on_signal)
    sim = make_simulator()
    try:
        sim.start()
        calibration = data_dir / f"{name}-calibration.json"
        if args.plate:
            # Calibrating is what writes the config's calibration; the truth stays beside it, for checking.
            save_calibration(data_dir / f"{name}-true-calibration.json", sim.true_calibration())
            camera = {k: getattr(setup.optics.camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
            atomic_write_bytes(data_dir / f"{name}-camera.json", (json.dumps(camera, indent=2) + "\n").encode())
        else:
            save_calibration(calibration, sim.true_calibration())
        text = station_config(data_dir, sim.port, sim.camera_url, calibration, args.views)
        atomic_write_bytes(setup.config_path, text.encode())
        print(f"{name} board on {sim.port}", flush=True)
        print(f"{name} camera on {sim.camera_url}", flush=True)
        print(f"station config written to {setup.config_path}", flush=True)
        if args.plate and plate_note:
            print(f"chessboard plate on the table; camera intrinsics in {data_dir / f'{name}-camera.json'}",
                  flush=True)
        print("ready (Ctrl-C to stop)", flush=True)
        generation = sim.generation
        while not stop.wait(0.2):
            if sim.generation != generation:
                generation = sim.generation
                print(f"workpiece generation {generation} on the table in a new pose", file=sys.stderr,
                      flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
        signal.signal(signal.SIGTERM, previous)
    print("stopped", file=sys.stderr)
    return 0
