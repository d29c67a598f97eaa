"""``station checkout V [--part NAME]``: move a part's head (undo); the next scan's parent is V.

Refused while this station's daemon is scanning (as the bench page refuses
with 409): the scan in flight was compared with the old head and would
commit beside V, not after it. Another station's scan of the same part
cannot be stopped from here; head moves by compare-and-set, so that scan
commits as a visible branch and never moves head away from V silently.
"""

from __future__ import annotations

import argparse
import sys

from station.cli import add_config_option
from station.commands.history import add_part_option
from station.config import StationConfig, config_from_args
from station.errors import DaemonError
from station.history import History
from station.state import BUSY_STATES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("checkout", help="make an earlier version the head of its part (nothing is deleted)",
                       description="Move the head of V's part to V. The next scan is compared with V's "
                                   "model; if V already has children, that scan starts a branch. Refused "
                                   "while this station is scanning.")
    add_config_option(p)
    p.add_argument("version", help="version id, v<id> or head (of --part)")
    add_part_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    busy = _scan_running(config)
    if busy is not None:
        print(f"station: checkout refused: a scan is running ({busy}); it was compared with the current "
              "head and would commit beside the version you check out. Check out when it has finished "
              "(`station status`)", file=sys.stderr)
        return 1
    with History.from_config(config) as history:
        version = history.checkout(args.version, args.part)
        children = history.children(version.id)
    note = f" (next scan branches beside {', '.join(map(str, children))})" if children else ""
    print(f"head of part {version.part} is version {version.id}{note}", file=sys.stderr)
    return 0


def _scan_running(config: StationConfig) -> str | None:
    """The daemon's status line while it scans; None when idle or not running."""
    from station.control import request

    try:
        reply = request(config.control_socket, {"op": "status"}, timeout_s=5.0)
    except (DaemonError, OSError):
        return None  # no daemon on this station: nothing is in flight here
    state = reply.get("state") if reply.get("ok") else None
    if isinstance(state, dict) and state.get("state") in BUSY_STATES:
        return str(state.get("status") or state.get("state"))
    return None
