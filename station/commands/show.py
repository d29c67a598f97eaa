"""``station show V [--json]``: one version in full."""

from __future__ import annotations

import argparse
import sys

from station.cli import add_config_option
from station.commands.history import add_part_option, summary_line, timings_line
from station.config import config_from_args
from station.history import History
from station.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("show", help="show one version",
                       description="A version's device, registration, regions and files (V: id, v3 or head).")
    add_config_option(p)
    p.add_argument("version", help="version id, v<id> or head (of --part)")
    add_part_option(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    with History.from_config(config) as history:
        v = history.get(args.version, args.part)
        head = history.head_id(v.part)
    if args.json:
        print_json(sys.stdout, {**v.to_dict(), "head": v.id == head})
        return 0
    device = v.device
    lines = [
        f"version {v.id}{' (head)' if v.id == head else ''}, parent {v.parent if v.parent is not None else '-'}",
        f"part      {v.part}, scanned at station {v.station or '-'}",
        f"created   {v.created.isoformat()}  by {v.trigger}",
        f"device    {device['driver']} {device['model']} serial {device['serial']} firmware {device['firmware']}"
        + (f" profile {device['profile']}" if device["profile"] else ""),
        f"scan      {v.points} points ({v.units})",
    ]
    if v.rmse is not None:
        lines.append(f"registered rmse {v.rmse:.4f} {v.units}, fitness {v.fitness:.3f}"
                     + (", AMBIGUOUS (near-symmetric part?)" if v.ambiguous else ""))
    if v.level_of_detection is not None:
        lines.append(f"level of detection {v.level_of_detection:.4f} {v.units}")
    lines.append(f"changes   {summary_line(v)}")
    for r in v.regions:
        lines.append(f"  region {r.get('id')}: {r.get('kind')}, volume {float(r.get('volume') or 0):.2f} "
                     f"{v.units}³, depth {float(r.get('max_depth') or 0):.2f} {v.units}, {r.get('points')} points")
    timing = timings_line(v.summary)
    if timing:
        lines.append(f"timings   {timing}")
    for role, f in sorted(v.files.items()):
        lines.append(f"file      {role:10} {f.path}")
    print("\n".join(lines))
    return 0
