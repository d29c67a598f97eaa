"""``station history [--part NAME | --all] [--station NAME] [--json]``: the versions, from the database.

A new process each run, so what it imports is most of its time: the rows
are read by :mod:`station.history.listing` through the database's own
driver (no SQLAlchemy, no numpy), and through :class:`History` only where
that cannot read them (a database to migrate, another driver).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from typing import Any

from station.cli import add_config_option
from station.config import StationConfig, config_from_args
from station.history.listing import open_listing
from station.history.records import Version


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


def read(args: argparse.Namespace, config: StationConfig) -> tuple[str | None, list[Version], dict[str, int | None]]:
    """The part listed (None: every part), its versions oldest first, and every part's head.

    Raises
    ------
    UnknownPartError
        ``--part`` names no part: an error, not an empty list.
    """
    listing = open_listing(config.db_url, config.data_dir, config.station_name)
    if listing is not None:
        with listing:
            part = None if args.all else (args.part or listing.current_part_name())
            return part, list(listing.versions(part, station=args.station)), listing.heads()
    from station.history import History

    with History.from_config(config) as history:
        part = None if args.all else (args.part or history.current_part_name())
        if part is not None:
            history.part(part)
        versions = history.versions(part, station=args.station)
        return part, versions, {p.name: p.head for p in history.parts()}


def print_entries(entries: list[dict[str, Any]]) -> None:
    """The JSON list as :func:`station.output.print_json` writes it, without loading numpy for it.

    The entries are plain values read back from the database; only a stored
    NaN or infinity (never written by the station) needs print_json's conversion to null.
    """
    try:
        text = json.dumps(entries, allow_nan=False)
    except (TypeError, ValueError):
        from station.output import print_json

        print_json(sys.stdout, entries)
        return
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    part, versions, heads = read(args, config)
    if args.json:
        print_entries([{**v.to_dict(), "head": v.id == heads.get(v.part)} for v in versions])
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
