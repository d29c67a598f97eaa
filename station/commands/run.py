"""``station run``: the daemon, in the foreground (systemd runs it as ``Type=notify``)."""

from __future__ import annotations

import argparse
import logging

from station.cli import add_config_option
from station.config import config_from_args, defaults_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the station daemon in the foreground",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Serve triggers, scan, register, detect changes, update the model "
                                   "and record each version, until SIGTERM/SIGINT.\n\nConfig keys:\n\n"
                                   + defaults_table())
    add_config_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from station.daemon import Daemon

    if not args.verbose:
        # A service's log is its journal: INFO and up, to stderr, unless -v asks for more.
        logging.getLogger().setLevel(logging.INFO)
        logging.getLogger("alembic").setLevel(logging.WARNING)  # migration chatter at every start
    config = config_from_args(args)
    return Daemon(config).run()
