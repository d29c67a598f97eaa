"""``station simulate ciclop``: a simulated BQ Ciclop (Horus 0.2 board, camera) in the foreground.

Serves the Horus firmware on a pty (as ``/dev/ttyUSB0`` would be) and the
camera on a Unix socket, over the workpiece file (re-read and put down again
whenever it changes), writes the true calibration and a complete station
config (``driver = "ciclop"``), prints where it serves, and runs until
Ctrl-C or SIGTERM. Horus's own host software can drive the pty.

With ``--plate`` the standard chessboard plate stands on the table instead,
for ``station calibrate``: the config then names a calibration file that
calibrating writes; the truth goes beside it as ``ciclop-true-calibration.json``
and the camera's intrinsics as ``ciclop-camera.json``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

from core.atomic import atomic_write_bytes
from core.calibration import ChessboardPlate
from core.errors import InputError
from drivers.digitizer.calibration import save_calibration
from simulators.ciclop.bench import CiclopSimulator
from simulators.ciclop.firmware import BANNER, HorusFaults
from simulators.digitizer.bench import SimulatorFaults
from simulators.digitizer.cli import _toml_string
from simulators.digitizer.scene import BenchOptics, plate_object


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ciclop", help="a BQ Ciclop: Horus 0.2 board on a pty, camera on a socket",
                       description="Serve a simulated Ciclop board (Horus 0.2 firmware) on a pty and its camera "
                                   "on a Unix socket, over a workpiece file, until stopped.")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--workpiece", help="workpiece mesh in mm (STL...); re-read when it changes")
    what.add_argument("--plate", action="store_true",
                      help="stand the standard chessboard plate on the table (for station calibrate)")
    p.add_argument("--write-config", required=True, metavar="STATION.toml",
                   help="write a station config that uses this simulator")
    p.add_argument("--seed", type=int, default=0, help="poses, optics imperfections, sensor noise")
    p.add_argument("--data-dir", help="station data directory (default: station-data beside the config)")
    p.add_argument("--socket", help="camera socket (default: <data-dir>/ciclop-camera.sock)")
    p.add_argument("--views", type=int, default=200, help="views per scan written to the config")
    p.add_argument("--width", type=int, default=320, help="camera width, pixels")
    p.add_argument("--height", type=int, default=240, help="camera height, pixels")
    p.add_argument("--view-width-mm", type=float, default=120.0,
                   help="width the camera sees at the turntable axis, mm")
    p.add_argument("--supersample", type=int, default=None,
                   help="rays per pixel side (default 2 with --plate, else 1)")
    p.add_argument("--reset-delay-s", type=float, default=1.0,
                   help="board boot time after the port opens (the bootloader waits about a second)")
    faults = p.add_argument_group("fault knobs")
    faults.add_argument("--no-banner", action="store_true", help="never print the firmware banner")
    faults.add_argument("--banner", default=BANNER, help="banner text (e.g. \"Horus 0.1 ['$' for help]\")")
    faults.add_argument("--stall-at-move", type=int, metavar="N", help="the board hangs half way through move N")
    faults.add_argument("--stop-answering-after", type=int, metavar="N", help="ignore command lines after N")
    faults.add_argument("--drop-after", type=int, metavar="N", help="unplug: close the port after N lines")
    faults.add_argument("--garbage-at", type=int, metavar="N", help="line noise before reply N")
    faults.add_argument("--camera-stop-after", type=int, metavar="N", help="camera stalls after N frames")
    p.set_defaults(func=run)


def station_config(data_dir: Path, port: str, camera_url: str, calibration: Path, views: int) -> str:
    """The text of a complete station config for this simulator."""
    return "\n".join([
        "# Written by `station simulate ciclop`; valid while that simulator runs.",
        "[station]",
        f"data_dir = {_toml_string(data_dir)}",
        "",
        "[scanner]",
        'driver = "ciclop"',
        f"port = {_toml_string(port)}",
        f"camera = {_toml_string(camera_url)}",
        f"calibration = {_toml_string(calibration)}",
        f"views = {views}",
        "speed_deg_s = 180.0",
        "acceleration_deg_s2 = 720.0",
        "",
        "[control]",
        f"socket = {_toml_string(data_dir / 'station.sock')}",
        "",
    ])


def _check(args: argparse.Namespace, supersample: int) -> None:
    for name, value in (("views", args.views), ("width", args.width), ("height", args.height),
                        ("supersample", supersample)):
        if value < 1:
            raise InputError(f"--{name} must be positive, got {value}")
    if not args.view_width_mm > 0:
        raise InputError(f"--view-width-mm must be positive, got {args.view_width_mm}")
    if args.reset_delay_s < 0:
        raise InputError(f"--reset-delay-s must be >= 0, got {args.reset_delay_s}")


def run(args: argparse.Namespace) -> int:
    workpiece = None if args.plate else Path(args.workpiece)
    if workpiece is not None and not workpiece.is_file():
        raise InputError("no such workpiece file", workpiece)
    supersample = args.supersample if args.supersample is not None else (2 if args.plate else 1)
    _check(args, supersample)
    config_path = Path(args.write_config).resolve()
    data_dir = Path(args.data_dir).resolve() if args.data_dir else config_path.parent / "station-data"
    socket_path = Path(args.socket).resolve() if args.socket else data_dir / "ciclop-camera.sock"
    data_dir.mkdir(parents=True, exist_ok=True)
    board_faults = HorusFaults(no_banner=args.no_banner, banner=args.banner, stall_at_move=args.stall_at_move,
                               stop_answering_after=args.stop_answering_after, drop_after=args.drop_after,
                               garbage_at=args.garbage_at)
    optics = BenchOptics.default(width=args.width, height=args.height, seed=args.seed,
                                 view_width_mm=args.view_width_mm)
    extra = [plate_object(ChessboardPlate())[0]] if args.plate else []
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = signal.signal(signal.SIGTERM, on_signal)
    sim = CiclopSimulator(workpiece, socket_path, board_faults=board_faults, seed=args.seed, optics=optics,
                          faults=SimulatorFaults(camera_stop_after_frames=args.camera_stop_after),
                          reset_delay_s=args.reset_delay_s, extra_objects=extra, supersample=supersample)
    try:
        sim.start()
        calibration = data_dir / "ciclop-calibration.json"
        if args.plate:
            save_calibration(data_dir / "ciclop-true-calibration.json", sim.true_calibration())
            camera = {k: getattr(optics.camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
            atomic_write_bytes(data_dir / "ciclop-camera.json", (json.dumps(camera, indent=2) + "\n").encode())
        else:
            save_calibration(calibration, sim.true_calibration())
        atomic_write_bytes(config_path, station_config(data_dir, sim.port, sim.camera_url, calibration,
                                                       args.views).encode())
        print(f"ciclop board on {sim.port}", flush=True)
        print(f"ciclop camera on {sim.camera_url}", flush=True)
        print(f"station config written to {config_path}", flush=True)
        print("ready (Ctrl-C to stop)", flush=True)
        generation = sim.generation
        while not stop.wait(0.2):
            if sim.generation != generation:
                generation = sim.generation
                print(f"workpiece generation {generation} on the table in a new pose", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
        signal.signal(signal.SIGTERM, previous)
    print("stopped", file=sys.stderr)
    return 0
