"""``station history [--part NAME | --all] [--station NAME] [--json]``: the versions, from the database."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from typing import Any

from station.cli import add_config_option
from station.config import config_from_args
from station.history import History, Version
from station.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("history", help="list the versions of a part",
                       description="List the versions of a part (default: this station's current part) "
                                   "as a tree: parent ids show branches; * marks the part's head.")
    add_config_option(p)
    add_part_option(p)
    p.add_argument("--all", action="store_true", help="every part's versions")
    p.add_argument("--station", default=None, help="only versions scanned at this station")
    p.add_argument("--json", action="store_true",
                   help="a JSON list; each version has id, parent, part, station, created, rmse, regions, "
                        "summary (with timings_s, cycle_s, peak_memory_mb), ...")
    p.set_defaults(func=run)


def add_part_option(parser: argparse.ArgumentParser) -> None:
    """``--part NAME``: which part ``head`` means (default: this station's current part)."""
    parser.add_argument("--part", default=None,
                        help="part name (default: this station's current part, see `station part use`)")


def summary_line(version: Version) -> str:
    removed = [r for r in version.regions if r.get("kind") == "removed"]
    added = [r for r in version.regions if r.get("kind") == "added"]
    parts = []
    if removed:
        parts.append(f"{len(removed)} removed ({sum(float(r.get('volume') or 0) for r in removed):.1f} {version.units}³)")
    if added:
        parts.append(f"{len(added)} added ({sum(float(r.get('volume') or 0) for r in added):.1f} {version.units}³)")
    return ", ".join(parts) or ("first version" if version.parent is None else "no change")


def timings_line(summary: Mapping[str, Any]) -> str:
    """``capture 3.1 s, register 0.8 s, ... (cycle 9.2 s, peak 812 MiB)`` from a version's summary."""
    stages = summary.get("timings_s") or {}
    if not stages:
        return ""
    text = ", ".join(f"{name} {float(s):.2f} s" for name, s in stages.items())
    extra = []
    if summary.get("cycle_s") is not None:
        extra.append(f"cycle {float(summary['cycle_s']):.2f} s")
    if summary.get("peak_memory_mb") is not None:
        extra.append(f"peak memory {float(summary['peak_memory_mb']):.0f} MiB")
    return text + (f" ({', '.join(extra)})" if extra else "")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    with History.from_config(config) as history:
        part = None if args.all else (args.part or history.current_part_name())
        if part is not None:
            history.part(part)  # an unknown part is an error, not an empty list
        versions = history.versions(part, station=args.station)
        heads = {p.name: p.head for p in history.parts()}
    if args.json:
        print_json(sys.stdout, [{**v.to_dict(), "head": v.id == heads.get(v.part)} for v in versions])
        return 0
    if not versions:
        print(f"no versions yet{'' if part is None else f' of part {part}'}", file=sys.stderr)
        return 0
    print(f"{'':1} {'id':>5} {'parent':>6}  {'part':12} {'station':12} {'created (UTC)':19}  "
          f"{'trigger':10} {'rmse':>8}  changes")
    for v in versions:
        rmse = "" if v.rmse is None else f"{v.rmse:.3f}"
        parent = "" if v.parent is None else str(v.parent)
        print(f"{'*' if v.id == heads.get(v.part) else ' '} {v.id:>5} {parent:>6}  {v.part:12} {v.station:12} "
              f"{v.created:%Y-%m-%d %H:%M:%S}  {v.trigger:10} {rmse:>8}  {summary_line(v)}")
    return 0
