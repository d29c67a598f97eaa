"""``station simulate digitizer``: a simulated Digitizer-style scanner in the foreground.

Serves the DGZ firmware on a pty and the camera on a Unix socket, over the
workpiece file (re-read and put down again whenever it changes), writes the
true calibration and a complete station config, prints where it serves, and
runs until Ctrl-C or SIGTERM.

With ``--plate`` the standard chessboard plate (:class:`ChessboardPlate`)
stands on the table instead, for ``station calibrate``: the config then
names a calibration file that does not exist yet (calibrating writes it);
the true calibration goes beside it as ``digitizer-true-calibration.json``
(to check a measured one against) and the camera's own intrinsics as
``digitizer-camera.json`` (what a camera calibrated beforehand would give).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from simulators.digitizer.bench import DigitizerSimulator, SimulatorFaults
from simulators.digitizer.firmware import FirmwareFaults
from simulators.simcli import add_common_arguments, prepare, serve, toml_string

logger = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("digitizer", help="a Digitizer-style laser turntable scanner (pty + camera socket)",
                       description="Serve a simulated Digitizer-style board on a pty and its camera on a "
                                   "Unix socket, over a workpiece file, until stopped.")
    faults = add_common_arguments(
        p, name="digitizer", views=90, reset_delay_s=2.0, reset_delay_help="board boot time after the port opens",
        supersample_help="rays per pixel side (default 2 with --plate, for sharp chessboard corners; else 1)")
    faults.add_argument("--banner", default=FirmwareFaults.banner, help="banner text (e.g. too-old firmware)")
    faults.add_argument("--stop-answering-after", type=int, metavar="N", help="ignore commands after N")
    faults.add_argument("--drop-after", type=int, metavar="N", help="close the port after N commands")
    faults.add_argument("--garbage-at", type=int, metavar="N", help="line noise before reply N")
    faults.add_argument("--checksum-error-at", type=int, metavar="N", help="reject numbered line N once")
    faults.add_argument("--camera-stop-after", type=int, metavar="N", help="camera stalls after N frames")
    p.set_defaults(func=run)


def station_config(data_dir: Path, port: str, camera_url: str, calibration: Path, views: int) -> str:
    """The text of a complete station config for this simulator."""
    return "\n".join([
        "# Written by `station simulate digitizer`; valid while that simulator runs.",
        "[station]",
        f"data_dir = {toml_string(data_dir)}",
        "",
        "[scanner]",
        'driver = "digitizer"',
        f"port = {toml_string(port)}",
        f"camera = {toml_string(camera_url)}",
        f"calibration = {toml_string(calibration)}",
        f"views = {views}",
        "speed_deg_s = 360.0",
        "",
        "[control]",
        f"socket = {toml_string(data_dir / 'station.sock')}",
        "",
    ])


def run(args: argparse.Namespace) -> int:
    setup = prepare(args, "digitizer")
    faults = SimulatorFaults(
        board=FirmwareFaults(no_banner=args.no_banner, banner=args.banner,
                             stop_answering_after=args.stop_answering_after, drop_after=args.drop_after,
                             garbage_at=args.garbage_at, checksum_error_at=args.checksum_error_at),
        camera_stop_after_frames=args.camera_stop_after)

    def make_simulator() -> DigitizerSimulator:
        return DigitizerSimulator(setup.workpiece, setup.socket_path, seed=args.seed, optics=setup.optics,
                                  faults=faults, reset_delay_s=args.reset_delay_s,
                                  extra_objects=setup.extra_objects, supersample=setup.supersample)

    return serve(args, setup, make_simulator, station_config, plate_note=True)
