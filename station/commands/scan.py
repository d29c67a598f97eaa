"""``station scan [--wait] [--json]``: ask the running daemon for a scan."""

from __future__ import annotations

import argparse
import os
import sys

from station.cli import add_config_option
from station.config import config_from_args
from station.control import stream
from station.errors import DaemonError
from station.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scan", help="trigger a scan on the running daemon",
                       description="Trigger a scan through the control socket. With --wait, return "
                                   "when the version is committed and print its id.")
    add_config_option(p)
    p.add_argument("--wait", action="store_true", help="wait until the version is committed")
    p.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds to wait with --wait (default 900)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    request = {"op": "scan", "wait": bool(args.wait), "pid": os.getpid()}
    replies = list(stream(config.control_socket, request, timeout_s=args.timeout))
    if not replies:
        raise DaemonError(f"{config.control_socket}: the daemon closed the connection without answering")
    first, last = replies[0], replies[-1]
    if args.json:
        print_json(sys.stdout, last if args.wait else first)
    if not first.get("ok"):
        print(f"station: scan refused: {first.get('error')}", file=sys.stderr)
        return 1
    if args.wait:
        if last.get("ok") and last.get("event") == "placement":
            print(f"placement {last.get('placement')} of {last.get('placements')} scanned: lay the part "
                  "another way and scan again", file=sys.stderr)
            return 0
        if last.get("event") is None:
            # The first reply only: the daemon went away mid-scan (killed, crashed, restarted).
            print(f"station: scan failed: the daemon closed the connection before the scan ended "
                  f"(ticket {first.get('ticket')}; see its log, e.g. journalctl -u scan-station)",
                  file=sys.stderr)
            return 1
        if not last.get("ok") or last.get("event") != "committed":
            print(f"station: scan failed: {last.get('error')}", file=sys.stderr)
            return 1
        if last.get("branch"):
            print(f"station: {last['branch']}", file=sys.stderr)
        if not args.json:
            print(last["version"])
    elif not args.json:
        print(f"scan {'queued' if first.get('queued') else 'started'} (ticket {first.get('ticket')})",
              file=sys.stderr)
    return 0
