"""``station history [--json]``: the versions, read straight from the database."""

from __future__ import annotations

import argparse
import sys

from station.cli import add_config_option
from station.config import config_from_args
from station.history import History, Version
from station.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("history", help="list the versions",
                       description="List every version (a tree: parent ids show branches); * marks head.")
    add_config_option(p)
    p.add_argument("--json", action="store_true",
                   help="a JSON list; each version has id, parent, created, rmse, regions, ...")
    p.set_defaults(func=run)


def summary_line(version: Version) -> str:
    removed = [r for r in version.regions if r.get("kind") == "removed"]
    added = [r for r in version.regions if r.get("kind") == "added"]
    parts = []
    if removed:
        parts.append(f"{len(removed)} removed ({sum(float(r.get('volume') or 0) for r in removed):.1f} {version.units}³)")
    if added:
        parts.append(f"{len(added)} added ({sum(float(r.get('volume') or 0) for r in added):.1f} {version.units}³)")
    return ", ".join(parts) or ("first version" if version.parent is None else "no change")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    with History.from_config(config) as history:
        versions = history.versions()
        head = history.head_id()
    if args.json:
        print_json(sys.stdout, [{**v.to_dict(), "head": v.id == head} for v in versions])
        return 0
    if not versions:
        print("no versions yet", file=sys.stderr)
        return 0
    print(f"{'':1} {'id':>4} {'parent':>6}  {'created (UTC)':19}  {'trigger':10} {'rmse':>8}  changes")
    for v in versions:
        rmse = "" if v.rmse is None else f"{v.rmse:.3f}"
        parent = "" if v.parent is None else str(v.parent)
        print(f"{'*' if v.id == head else ' '} {v.id:>4} {parent:>6}  {v.created:%Y-%m-%d %H:%M:%S}  "
              f"{v.trigger:10} {rmse:>8}  {summary_line(v)}")
    return 0
