"""``station simulate nextengine``: serve a simulated NextEngine-style scanner until stopped."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.io.atomic import atomic_write_bytes
from drivers.nextengine import constants as c
from simulators.nextengine.device import DeviceTiming, VirtualNextEngine
from simulators.nextengine.server import NextEngineServer
from simulators.noise import NOISE_PROFILES
from simulators.workpiece import WorkpieceFile


def add_parser(devices: argparse._SubParsersAction) -> None:
    p = devices.add_parser(
        "nextengine", help="a NextEngine-style USB turntable scanner",
        description="Serve a simulated NextEngine-style scanner on a Unix socket and write a station "
                    "config that points the daemon at it. The workpiece file is re-read whenever it "
                    "changes; each new version goes back on the turntable in a new random pose.")
    p.add_argument("--workpiece", required=True, help="the object on the turntable (STL, OBJ, PLY... in mm)")
    p.add_argument("--write-config", required=True, metavar="STATION.toml",
                   help="write a complete station config for this simulator here")
    p.add_argument("--profile", choices=sorted(NOISE_PROFILES), default=None,
                   help="noise profile for every mode (default: nextengine-macro / nextengine-wide by mode)")
    p.add_argument("--seed", type=int, default=0, help="seeds poses and noise")
    p.add_argument("--data-dir", default=None,
                   help="station data dir written into the config (default: station-data beside it)")
    p.add_argument("--socket", default=None, help="simulator socket (default: <data-dir>/nextengine.sock)")
    p.add_argument("--views", type=int, default=8, help="turntable views per scan in the config")
    p.add_argument("--mode", choices=sorted(c.MODES), default="macro", help="scan mode in the config")
    p.add_argument("--serial", default="NXS-SIM-0001", help="the simulated unit's serial number")
    p.add_argument("--exposure-s", type=float, default=DeviceTiming.exposure_s,
                   help="simulated time per view, on top of turning the table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config_path = Path(args.write_config).absolute()
    data_dir = Path(args.data_dir).absolute() if args.data_dir else config_path.parent / "station-data"
    socket_path = Path(args.socket).absolute() if args.socket else data_dir / "nextengine.sock"
    if not 1 <= args.views <= c.MAX_VIEWS:
        raise InputError(f"--views must be in 1..{c.MAX_VIEWS}, got {args.views}")
    if args.exposure_s < 0:
        raise InputError(f"--exposure-s must be >= 0, got {args.exposure_s}")
    if len(str(socket_path)) > 100:  # sun_path holds 108 bytes
        raise InputError("socket path too long for a Unix socket (use --socket)", socket_path)
    workpiece = WorkpieceFile(args.workpiece)
    first = workpiece.current()  # bad files fail here, with exit code 2
    device = VirtualNextEngine(workpiece, serial=args.serial, profile=args.profile, seed=args.seed,
                               timing=DeviceTiming(exposure_s=args.exposure_s))
    data_dir.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with NextEngineServer([device], socket_path):
            write_station_config(config_path, data_dir=data_dir, socket_path=socket_path,
                                 views=args.views, mode=args.mode)
            for step in first.repair_steps:
                print(f"workpiece repaired: {step}", file=sys.stderr)
            print(f"nextengine simulator serving at sim://{socket_path} (config {config_path})", flush=True)
            while not stop.wait(0.5):
                # Load a changed workpiece between scans rather than at the next trigger.
                if device.refresh():
                    print(f"workpiece generation {device.generation} on the table in a new pose",
                          flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("nextengine simulator stopped", file=sys.stderr)
    return 0


def write_station_config(path: Path, *, data_dir: Path, socket_path: Path, views: int,
                         mode: str) -> None:
    """A complete station config pointing the daemon at the simulator (written atomically)."""
    tables: dict[str, dict[str, Any]] = {
        "station": {"data_dir": str(data_dir)},
        "scanner": {"driver": "nextengine", "url": f"sim://{socket_path}", "views": views, "mode": mode},
        "control": {"socket": str(data_dir / "station.sock")},
    }
    lines = ["# Written by `station simulate nextengine`: a simulated NextEngine-style scanner.", ""]
    for table, values in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in values.items()]
        lines.append("")
    atomic_write_bytes(path, "\n".join(lines).encode())


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'
