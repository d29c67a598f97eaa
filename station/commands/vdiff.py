"""``station vdiff V1 V2 --out DIR``: what changed from version V1 to version V2."""

from __future__ import annotations

import argparse
import sys

from station.cli import add_config_option
from station.commands.history import add_part_option
from station.config import config_from_args
from station.history import History
from station.history.diff import diff_versions
from station.output import check_output_dir, print_json, stdout_reserved


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("vdiff", help="compare two versions of the history",
                       description="Detect changes from V1's model to V2's scan (any two versions, "
                                   "across branches); write changes.json, labels and deviation images.")
    add_config_option(p)
    p.add_argument("older", help="version id, v<id> or head")
    p.add_argument("newer", help="version id, v<id> or head")
    p.add_argument("--out", required=True, help="output folder")
    add_part_option(p)
    p.add_argument("--tolerance", type=float, default=None, help="fixed threshold, scan units")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print changes.json to stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_output_dir(args.out)
    config = config_from_args(args)
    with stdout_reserved() as out, History.from_config(config) as history:
        result, paths = diff_versions(history, args.older, args.newer, args.out,
                                      tolerance=args.tolerance, seed=args.seed, part=args.part)
        if args.json:
            print_json(out, result.to_dict())
    for region in result.regions:
        d = region.to_dict()
        print(f"region {d['id']}: {d['kind']}, volume {d['volume']:.2f}, depth {d['max_depth']:.2f}",
              file=sys.stderr)
    print(f"{len(result.regions)} region(s); wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    return 0
