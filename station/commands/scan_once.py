"""``station scan-once --config STATION.toml -o SCAN.ply``: one capture through the real driver.

For trying the hardware path by hand (no daemon, no history): open the
configured scanner, capture, write the merged cloud with its ``view``
property (and normals when the scanner sends them).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

from core.io.files import write_ply
from station.cli import add_config_option
from station.errors import ConfigError
from station.output import print_json, stdout_reserved


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scan-once", help="capture one scan with the configured scanner, no daemon",
                       description="Open the scanner named in the config's [scanner] table, capture "
                                   "one scan and write it as PLY (with a 'view' property).")
    add_config_option(p)
    p.add_argument("-o", "--output", required=True, help="output PLY")
    p.add_argument("--views", type=int, default=None, help="override the config's views")
    p.add_argument("--json", action="store_true", help="print what was captured as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drivers.base import scanner_from_config
    from drivers.errors import DriverConfigError

    path = Path(args.config or "/etc/scan-station/station.toml")
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable config ({' '.join(str(exc).split())})") from exc
    settings = raw.get("scanner")
    if not isinstance(settings, dict):
        raise ConfigError(f"{path}: [scanner] table is missing")
    try:
        scanner = scanner_from_config(settings)
    except DriverConfigError as exc:
        raise ConfigError(f"{path}: [scanner] {exc}") from exc
    with stdout_reserved() as out:
        with scanner:
            identity = scanner.identify()
            scan = scanner.capture(views=args.views, progress=_progress)
        print(file=sys.stderr)
        write_ply(args.output, scan.cloud.points, scan.cloud.normals, dict(scan.cloud.fields))
        summary = {"output": str(args.output), "points": len(scan.cloud), "views": scan.views,
                   "mode": scan.mode, "serial": identity.serial, "firmware": identity.firmware,
                   "seconds": round(scan.finished_s - scan.started_s, 3)}
        if args.json:
            print_json(out, summary)
        else:
            print(f"wrote {summary['points']} points from {scan.views} views to {args.output} "
                  f"({identity.model}, serial {identity.serial})", file=out)
    return 0


def _progress(done: int, total: int) -> None:
    bar = "#" * round(20 * done / total)
    print(f"\rscanning [{bar:<20}] {done}/{total}", end="", file=sys.stderr, flush=True)
