"""``station migrate --to URL [--rename OLD=NEW ...] [--json]``: move this station's history into a shop database.

Copies every part, version, file and head of the configured history (its
SQLite database and blob store) into the database at URL (typically the
shop's ``postgresql+psycopg://user@host/db``), checks every file's hash as
the target stores it, and leaves the source untouched. Then point the
station at the shop: ``[station] database_url = "URL"``.
"""

from __future__ import annotations

import argparse
import sys

from core.errors import InputError
from station.cli import add_config_option
from station.config import config_from_args
from station.history import History
from station.history.schema import safe_url
from station.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("migrate", help="copy this station's history into a shop database",
                       description="Copy every part, version, file and head into the database at --to, "
                                   "verifying each file's hash there. The source is left as it is.")
    add_config_option(p)
    p.add_argument("--to", required=True, metavar="URL", help="target database URL "
                   "(postgresql+psycopg://user@host/db)")
    p.add_argument("--rename", action="append", default=[], metavar="OLD=NEW",
                   help="copy part OLD as NEW (when the shop already has a part of that name)")
    p.add_argument("--json", action="store_true", help="print the id mapping and counts as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from station.history.transfer import copy_history

    config = config_from_args(args)
    renames = _renames(args.rename)
    if args.to == config.db_url:
        raise InputError(f"--to {safe_url(args.to)} is this station's own database")
    with History.from_config(config) as source, \
            History(args.to, config.data_dir, station=config.station_name) as target:
        report = copy_history(source, target, renames)
    if args.json:
        print_json(sys.stdout, report.to_dict())
    mapping = ", ".join(f"{a}→{b}" for a, b in list(report.ids.items())[:12])
    more = " ..." if len(report.ids) > 12 else ""
    print(f"copied {len(report.ids)} versions of {len(report.parts)} part(s), {report.files} files "
          f"({report.bytes} bytes), {report.verified} hashes verified, into {safe_url(args.to)}"
          + (f"; version ids {mapping}{more}" if report.ids else ""), file=sys.stderr)
    print(f"now set [station] database_url = \"{safe_url(args.to)}\" in {config.path or 'the config'}",
          file=sys.stderr)
    return 0


def _renames(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        old, sep, new = pair.partition("=")
        if not sep or not old or not new:
            raise InputError(f"--rename {pair!r}: expected OLD=NEW")
        out[old] = new
    return out
