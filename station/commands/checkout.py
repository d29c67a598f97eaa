"""``station checkout V``: move head (undo); the next scan's parent is V, so carving on branches."""

from __future__ import annotations

import argparse
import sys

from station.cli import add_config_option
from station.config import config_from_args
from station.history import History


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("checkout", help="make an earlier version the head (nothing is deleted)",
                       description="Move head to V. The next scan is compared with V's model; if V "
                                   "already has children, that scan starts a branch.")
    add_config_option(p)
    p.add_argument("version", help="version id, v<id> or head")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    with History.from_config(config) as history:
        version = history.checkout(args.version)
        children = [v.id for v in history.versions() if v.parent == version.id]
    note = f" (next scan branches beside {', '.join(map(str, children))})" if children else ""
    print(f"head is version {version.id}{note}", file=sys.stderr)
    return 0
