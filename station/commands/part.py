"""``station part new NAME [--model FILE] | list [--json] | use NAME``: the parts of the shop.

Each part has its own version tree and head. ``use`` chooses the part this
station's next scan belongs to (the bench page's part picker does the same).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from core.errors import InputError
from station.cli import add_config_option
from station.config import config_from_args
from station.history import History
from station.output import print_json

MODEL_SUFFIXES = (".stl", ".obj", ".off", ".ply", ".3mf", ".step", ".stp")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("part", help="make, list and choose parts (each has its own versions)",
                       description="Parts of the shop: each has its own version tree and head.")
    add_config_option(p)
    actions = p.add_subparsers(dest="part_action", metavar="ACTION", required=True)
    new = actions.add_parser("new", help="make a part, optionally from its starting model")
    add_config_option(new)
    new.add_argument("name", help="part name (letters, digits, . _ -)")
    new.add_argument("--model", default=None, help="starting model: mesh (STL, OBJ, PLY, 3MF...) or STEP")
    listing = actions.add_parser("list", help="every part with its head and number of versions")
    add_config_option(listing)
    listing.add_argument("--json", action="store_true")
    use = actions.add_parser("use", help="the part this station's next scan belongs to")
    add_config_option(use)
    use.add_argument("name")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if args.part_action == "new" and args.model is not None:
        _check_model(Path(args.model))
    with History.from_config(config) as history:
        if args.part_action == "new":
            part = history.new_part(args.name, args.model)
            print(f"part {part.name} created" + (f" from {args.model}" if args.model else
                                                 " (its first scan makes its model)"), file=sys.stderr)
            return 0
        if args.part_action == "use":
            part = history.use_part(args.name)
            head = f"head is version {part.head}" if part.head is not None else "no versions yet"
            print(f"station {history.station}: next scans belong to part {part.name} ({head})", file=sys.stderr)
            return 0
        parts = history.parts()
        current = history.current_part_name()
    if args.json:
        print_json(sys.stdout, [{**p.to_dict(), "current": p.name == current} for p in parts])
        return 0
    print(f"{'':1} {'part':20} {'versions':>8} {'head':>6}  {'model':6} created by")
    for p in parts:
        model = p.model.suffix.lstrip(".") if p.model else "-"
        head = "" if p.head is None else str(p.head)
        print(f"{'*' if p.name == current else ' '} {p.name:20} {p.versions:>8} {head:>6}  {model:6} "
              f"{p.station or '-'} {p.created:%Y-%m-%d %H:%M}")
    return 0


def _check_model(path: Path) -> None:
    """The model must be a readable mesh or STEP file before anything is stored."""
    if path.suffix.lower() not in MODEL_SUFFIXES:
        raise InputError(f"a starting model is a mesh or STEP file ({', '.join(MODEL_SUFFIXES)}), "
                         f"not {path.suffix or 'a file without suffix'}", path)
    from core.io.files import read_geometry

    geometry = read_geometry(path)
    if geometry.mesh is None and geometry.kind != "brep":
        raise InputError("a starting model must be a mesh or STEP model, not a point cloud", path)
