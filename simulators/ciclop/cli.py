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
from pathlib import Path

from simulators.ciclop.bench import CiclopSimulator
from simulators.ciclop.firmware import BANNER, HorusFaults
from simulators.digitizer.bench import SimulatorFaults
from simulators.simcli import add_common_arguments, prepare, serve, toml_string


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ciclop", help="a BQ Ciclop: Horus 0.2 board on a pty, camera on a socket",
                       description="Serve a simulated Ciclop board (Horus 0.2 firmware) on a pty and its camera "
                                   "on a Unix socket, over a workpiece file, until stopped.")
    faults = add_common_arguments(
        p, name="ciclop", views=200, reset_delay_s=1.0,
        reset_delay_help="board boot time after the port opens (the bootloader waits about a second)",
        supersample_help="rays per pixel side (default 2 with --plate, else 1)")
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
        f"data_dir = {toml_string(data_dir)}",
        "",
        "[scanner]",
        'driver = "ciclop"',
        f"port = {toml_string(port)}",
        f"camera = {toml_string(camera_url)}",
        f"calibration = {toml_string(calibration)}",
        f"views = {views}",
        "speed_deg_s = 180.0",
        "acceleration_deg_s2 = 720.0",
        "",
        "[control]",
        f"socket = {toml_string(data_dir / 'station.sock')}",
        "",
    ])


def run(args: argparse.Namespace) -> int:
    setup = prepare(args, "ciclop")
    board_faults = HorusFaults(no_banner=args.no_banner, banner=args.banner, stall_at_move=args.stall_at_move,
                               stop_answering_after=args.stop_answering_after, drop_after=args.drop_after,
                               garbage_at=args.garbage_at)

    def make_simulator() -> CiclopSimulator:
        return CiclopSimulator(setup.workpiece, setup.socket_path, board_faults=board_faults, seed=args.seed,
                               optics=setup.optics,
                               faults=SimulatorFaults(camera_stop_after_frames=args.camera_stop_after),
                               reset_delay_s=args.reset_delay_s, extra_objects=setup.extra_objects,
                               supersample=setup.supersample)

    return serve(args, setup, make_simulator, station_config)
